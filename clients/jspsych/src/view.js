/**
 * The trials' DOM: pictures, the map, messages. Text from the participant or the service
 * is always set as text, never as HTML; only the map's SVG (drawn by the service, its
 * labels escaped there) and the experimenter's prompt are HTML.
 */

const STYLE_ID = "protocomm-style";
/** The map's classes are those of the service's own token pages (static/style.css). */
const STYLE = `
.protocomm-trial { max-width: 960px; margin: 0 auto; text-align: center; }
.protocomm-pictures { display: flex; flex-wrap: wrap; gap: 12px; justify-content: center; margin: 16px 0; }
.protocomm-picture { padding: 4px; border: 4px solid transparent; border-radius: 8px; background: none; }
.protocomm-picture img { display: block; image-rendering: pixelated; }
button.protocomm-picture { cursor: pointer; }
button.protocomm-picture:hover:not(:disabled), button.protocomm-picture:focus-visible { border-color: #9bb7e6; }
.protocomm-picture.protocomm-target { border-color: #f0a020; }
.protocomm-picture.protocomm-chosen { border-color: #2f6fd6; }
.protocomm-picture.protocomm-right { border-color: #1e8e3e; }
.protocomm-picture.protocomm-wrong { border-color: #c0392b; }
.protocomm-caption { width: min(32em, 90%); font-size: 1.1em; padding: .3em; }
.protocomm-status { min-height: 1.5em; margin: .6em 0; }
.protocomm-problem { color: #c0392b; }
.protocomm-map { max-width: 460px; margin: 0 auto; }
.protocomm-map svg { width: 100%; height: auto; background: #fff; border-radius: 8px; }
.protocomm-map .space .frame { fill: none; stroke: #d5dae1; }
.protocomm-map .space .known { fill: #2f6fd6; }
.protocomm-map .space .label { font-size: 13px; fill: #1d232a; }
.protocomm-map .space .leader { stroke: #7a8594; stroke-width: 1; }
.protocomm-map .space .new { fill: #f0a020; stroke: #8a5a00; stroke-width: 2; }
.protocomm-map .space .new-mark { font-size: 13px; font-weight: 700; fill: #1d232a; }
`;

/** Add the trials' stylesheet to the page once. */
export function addStyle(doc) {
  if (doc.getElementById(STYLE_ID)) return;
  const style = doc.createElement("style");
  style.id = STYLE_ID;
  style.textContent = STYLE;
  doc.head.appendChild(style);
}

/**
 * An element with attributes, classes and children (strings become text).
 * @param {Document} doc
 * @param {string} tag
 * @param {Record<string, string>} [attributes]
 * @param {(Node | string)[]} [children]
 */
export function element(doc, tag, attributes = {}, children = []) {
  const node = doc.createElement(tag);
  for (const [name, value] of Object.entries(attributes)) node.setAttribute(name, value);
  for (const child of children) node.append(child);
  return node;
}

/**
 * The pictures in screen order: buttons when the participant picks one, else figures.
 * @param {Document} doc
 * @param {string[]} urls object URLs in screen order
 * @param {number} size px
 * @param {{clickable: boolean, target?: number}} how
 */
export function pictures(doc, urls, size, how) {
  const row = element(doc, "div", { class: "protocomm-pictures" });
  const items = urls.map((url, i) => {
    const image = element(doc, "img", {
      src: url,
      width: String(size),
      height: String(size),
      alt: how.target === i ? `picture ${i + 1}, the marked one` : `picture ${i + 1}`,
    });
    const attributes = { class: "protocomm-picture", "data-index": String(i) };
    const item = how.clickable
      ? element(doc, "button", { ...attributes, type: "button" }, [image])
      : element(doc, "div", attributes, [image]);
    if (how.target === i) item.classList.add("protocomm-target");
    row.append(item);
    return item;
  });
  return { row, items };
}

/**
 * Replace the trial's content with a problem and a button that ends the trial.
 * @param {HTMLElement} display
 * @param {string} message
 * @param {() => void} onContinue
 */
export function showProblem(display, message, onContinue) {
  const doc = display.ownerDocument;
  const button = element(doc, "button", { type: "button", class: "jspsych-btn" }, ["Continue"]);
  button.addEventListener("click", onContinue, { once: true });
  display.replaceChildren(
    element(doc, "div", { class: "protocomm-trial" }, [
      element(doc, "p", { class: "protocomm-problem", role: "alert" }, [message]),
      button,
    ]),
  );
}
