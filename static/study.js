// Enhances the participant pages; each works without it (plain forms, post/redirect/get).
//
// - Forms marked data-inline are sent in the background and the page the server answers
//   with (the next one) replaces this one: one request per answer instead of a post and a
//   redirect.
// - The Back button stays in the study: every page shown this way gets a history entry of
//   its own address (the page's data-url, a game round's feedback page; else the same
//   address), and going back to any of them shows what the server says is current (the
//   question to answer now, never an answered one; a feedback page shows the same feedback,
//   as a reload does).
// - After each answer the new page's main control (or its heading) takes the focus and a
//   live region announces the page, so screen readers follow; the control stays in the Tab
//   order.
// - A text box near its limit (maxlength: a message's, a label's) counts its characters,
//   so that nothing is cut off unnoticed (without the script the page says the limit).
// - Labels typed but not sent are kept in sessionStorage (per trial) and survive a reload.
"use strict";

const LABELS = "protocomm:labels:"; // + the trial's public id

function announce(text) {
  const region = document.getElementById("announce");
  if (!region) return;
  region.textContent = "";
  // A change after a pause is announced even when the text is the same as before.
  setTimeout(() => { region.textContent = text; }, 100);
}

// The refused answer's message, else what the page asks to focus (the done page's "Submit
// HIT"), else its heading; the page's title (and its status notice) is announced.
function focusPage(main) {
  const error = main.querySelector("#error");
  const target = error || main.querySelector("[autofocus]") || main.querySelector("h1");
  if (!target) return;
  // Only an element that cannot take the focus (a heading, the message) gets tabindex=-1: on
  // a button or a link it would take the control out of the Tab order.
  if (target.tabIndex < 0 && !target.hasAttribute("tabindex")) target.setAttribute("tabindex", "-1");
  target.focus();
  // A notice of the game between people (the partner away, or replaced) is said with the page.
  const notice = main.querySelector(".notice[role=status]:not([hidden])");
  const page = notice ? `${document.title}. ${notice.textContent.trim()}` : document.title;
  announce(error ? error.textContent.trim() : page);
}

// From 80% of the limit the box's counter (data-counter) says "450 of 500 characters".
function countCharacters(main) {
  for (const box of main.querySelectorAll("input[maxlength][data-counter]")) {
    const counter = document.getElementById(box.dataset.counter);
    if (!counter) continue;
    const plain = counter.textContent; // the limit, as the page says it without the script
    const hidden = counter.hidden;
    const update = () => {
      const used = box.value.length;
      const max = box.maxLength;
      const near = used >= 0.8 * max;
      counter.hidden = hidden && !near;
      counter.classList.toggle("full", used >= max);
      if (!near) counter.textContent = plain;
      else if (used < max) counter.textContent = `${used} of ${max} characters`;
      else counter.textContent = `${used} of ${max} characters: the limit, nothing more fits`;
    };
    box.addEventListener("input", update);
    update();
  }
}

function storage() {
  try {
    return window.sessionStorage; // may throw where storage is switched off
  } catch {
    return null;
  }
}

// Restore the current trial's unsent labels and keep them as they are typed; drop those of
// every other trial (answered ones: the server accepted them).
function keepLabels(main) {
  const store = storage();
  if (!store) return;
  const form = main.querySelector("form[data-trial]");
  const key = form ? LABELS + form.dataset.trial : null;
  for (let i = store.length - 1; i >= 0; i--) {
    const name = store.key(i);
    if (name && name.startsWith(LABELS) && name !== key) store.removeItem(name);
  }
  const boxes = form ? [...form.querySelectorAll("input[type=text]")] : [];
  if (!boxes.length) return;
  try {
    const saved = JSON.parse(store.getItem(key) || "[]");
    boxes.forEach((box, i) => {
      if (!box.value && typeof saved[i] === "string") box.value = saved[i];
    });
  } catch {
    store.removeItem(key);
  }
  form.addEventListener("input", () => {
    try {
      store.setItem(key, JSON.stringify(boxes.map((box) => box.value)));
    } catch {
      // storage full: the labels are still on the page
    }
  });
}

function show(page, { newEntry, address }) {
  const main = page.querySelector("main");
  if (!main) throw new Error("no page in the answer");
  // DOMParser parses without scripts, so a <noscript>'s content is real elements here (the
  // presence frame would load, refreshing itself): a page with scripts needs none of it.
  for (const fallback of main.querySelectorAll("noscript")) fallback.remove();
  document.title = page.title;
  document.querySelector("main").replaceWith(main);
  const refresh = page.querySelector('head > meta[http-equiv="refresh"]'); // not a <noscript> one
  if (refresh) document.head.append(refresh); // the done page's return to the platform
  // A feedback page has its own address; a page a link asked for, the link's.
  const url = main.dataset.url || address || location.href;
  if (newEntry) history.pushState({ study: "page" }, "", url);
  else if (main.dataset.url) history.replaceState(history.state || { study: "page" }, "", url);
  window.scrollTo(0, 0);
  keepLabels(main);
  countCharacters(main);
  followLive(main);
  focusPage(main);
}

// The page at `url` (with `body`, URLSearchParams: the answer posted there): { page, ok }.
// Over the live socket where one is open, else (or where the socket says so) over HTTP.
async function fetchPage(url, body) {
  const asked = await askSocket(url, body);
  if (asked) return asked;
  const init = body ? { method: "POST", body, headers: { "X-Next-Page": "inline" } } : {};
  const response = await fetch(url, { credentials: "same-origin", cache: "no-store", ...init });
  const page = pageOf(await response.text());
  if (!page) throw new Error(`no page in the answer (HTTP ${response.status})`);
  return { page, ok: response.ok };
}

function pageOf(html) {
  const page = new DOMParser().parseFromString(html, "text/html");
  return page.querySelector("main") ? page : null;
}

// Back (or Forward) to one of this study's entries, or a page restored from the browser's
// back-forward cache: show the page that is current now.
async function showCurrent() {
  try {
    const { page } = await fetchPage(location.href);
    show(page, { newEntry: false });
  } catch (error) {
    console.warn(error);
    location.reload();
  }
}

// Games between people: a waiting page (data-live) follows its event stream. The partner
// away or back shows or hides the notice; any other event (paired, a message, a pick, the
// game's end) shows what the server says is current, a pick on the speaker's page its
// round's feedback (data-go). A feedback page (data-stay) follows the stream only for the
// notice (and as the participant's sign of life): its Next button moves on. A "read" on
// the speaker's waiting page shows its data-read texts in place, and moves no page on.
//
// One live link per document: the pages shown in place (an answer's, an event's, Next's)
// keep following it, so moving on costs no reconnect (each would cost the server a full look
// at presence, the partner and the deadlines, and a closed link counts towards "away").
// The link is a WebSocket to the stream's address where one opens, else an EventSource.
// Over the socket the page also asks for the pages it shows (the answer's, an event's,
// Next's): one frame each way instead of a request; an ask the server answers "over HTTP"
// (an error, a page of another kind), or does not answer in time, is made over HTTP.
// A dropped socket is opened again after a second, from the last event it received, as
// EventSource does by itself (Last-Event-ID). A page knows the last event it reflects (its
// stream address's after=N, read with the state it shows): events up to it change nothing
// on it; one after it that the page shows already costs a second look, never a missed one.
// While the next page is on its way (the participant's own move, or a page an event asked
// for), events wait and are handled once it shows: the move's own event is then one the
// page reflects.
const ASK_TIMEOUT_MS = 10000;
const RECONNECT_MS = 1000;
const CLOSE_DONE = 1000; // the server has nothing more to follow
let liveLink = null; // { path, prefix, socket | source }: the live link open
let socketsOpen = false; // a socket has opened in this document
let socketsFail = false; // the first never did: this document uses EventSource
let lastSeq = 0; // the last event the link received
let following = null; // { main, live, after }: the page shown; null while the next one comes
let held = []; // events received while no page followed
let asks = 0;
const asked = new Map(); // ask number -> its answer's resolve

function stopFollowing() {
  const old = liveLink;
  liveLink = null; // first: the closing link's events and close are no longer this page's
  if (old) (old.socket || old.source).close();
  following = null;
  held = [];
}

function holdEvents() {
  following = null;
}

function receive(from, event) {
  if (from !== liveLink) return; // a link this page no longer follows
  if (event.seq !== null) lastSeq = Math.max(lastSeq, event.seq);
  if (following) react(event);
  else held.push(event);
}

function openSocket(path) {
  const address = new URL(`${path}?after=${lastSeq}`, location.href);
  address.protocol = address.protocol === "https:" ? "wss:" : "ws:";
  let socket;
  try {
    socket = new WebSocket(address.href);
  } catch (error) { // refused before it tries (a policy of the page or the browser)
    console.warn(error);
    socketsFail = true;
    return openSource(path);
  }
  const mine = { path, prefix: path.replace(/\/events$/, ""), socket };
  liveLink = mine;
  socket.addEventListener("open", () => {
    socketsOpen = true;
  });
  socket.addEventListener("message", (message) => {
    const frame = JSON.parse(message.data);
    if ("answer" in frame) return answered(frame);
    for (const event of frame.events || []) receive(mine, event);
  });
  socket.addEventListener("close", (closing) => {
    for (const [number, resolve] of asked) if (resolve.socket === socket) answered({ answer: number, status: null });
    if (liveLink !== mine) return;
    if (!socketsOpen) {
      socketsFail = true; // no socket this way (a proxy, a policy): the event stream instead
      openSource(path);
    } else if (closing.code === CLOSE_DONE) {
      liveLink = null; // a next page that is live opens one again
    } else {
      setTimeout(() => { if (liveLink === mine) openSocket(path); }, RECONNECT_MS);
    }
  });
}

function openSource(path) {
  const source = new EventSource(new URL(`${path}?after=${lastSeq}`, location.href).href);
  const mine = { path, source };
  liveLink = mine;
  source.addEventListener("game", (message) => receive(mine, JSON.parse(message.data)));
  source.addEventListener("error", () => {
    if (source.readyState === EventSource.CLOSED && liveLink === mine) liveLink = null;
  });
}

// The page at `url` (`body`: an answer posted there) over the open socket: { page, ok }, or
// null where it is to come over HTTP (no socket, another address, the server says so).
function askSocket(url, body) {
  const socket = liveLink && liveLink.socket;
  const address = new URL(url, location.href);
  const ours = address.origin === location.origin && !address.search
    && (address.pathname === liveLink?.prefix || address.pathname.startsWith(`${liveLink?.prefix}/`));
  const form = body ? Object.fromEntries(body) : null;
  const plain = !body || [...body.keys()].length === Object.keys(form).length; // no name twice
  if (!socket || socket.readyState !== WebSocket.OPEN || !ours || !plain) return Promise.resolve(null);
  const number = ++asks;
  return new Promise((resolve) => {
    const timer = setTimeout(() => answered({ answer: number, status: null }), ASK_TIMEOUT_MS);
    const done = (frame) => {
      clearTimeout(timer);
      const page = frame.status === null ? null : pageOf(frame.html);
      resolve(page ? { page, ok: frame.status < 300 } : null);
    };
    done.socket = socket;
    asked.set(number, done);
    socket.send(JSON.stringify({ ask: number, path: address.pathname, form }));
  });
}

function answered(frame) {
  const done = asked.get(frame.answer);
  asked.delete(frame.answer);
  if (done) done(frame);
}

function followLive(main) {
  const live = main.querySelector("[data-live]");
  if (!live || !(window.WebSocket || window.EventSource)) return stopFollowing();
  const url = new URL(live.dataset.live, location.href);
  if (!liveLink || url.pathname !== liveLink.path) {
    stopFollowing();
    lastSeq = Number(url.searchParams.get("after") || 0);
    if (window.WebSocket && !socketsFail) openSocket(url.pathname);
    else openSource(url.pathname);
  }
  const countdown = main.querySelector("#countdown");
  if (countdown) tick(countdown);
  following = { main, live, after: Number(url.searchParams.get("after") || 0) };
  const waiting = held;
  held = [];
  for (const event of waiting) if (react(event)) break;
}

// One event on the page followed; true when it moves the page on.
function react(event) {
  const { main, live, after } = following;
  if (event.seq !== null && event.seq <= after) return false; // the page shows it already
  const away = main.querySelector("#partner-away");
  if (event.kind === "away" || event.kind === "back") {
    if (away) away.hidden = event.kind === "back";
    if (away && event.kind === "away") announce(away.textContent.trim());
    return false;
  }
  if (event.kind === "read") {
    // The speaker's waiting page says the partner reads: its texts for that are on it. Any
    // other page it leaves as it is (the listener's own read, shown; a round moved past).
    for (const element of main.querySelectorAll("[data-read]")) element.textContent = element.dataset.read;
    return false;
  }
  if ("stay" in live.dataset) return false;
  holdEvents();
  const next = event.kind === "pick" && live.dataset.go ? live.dataset.go : location.href;
  fetchPage(next)
    .then(({ page }) => {
      if (main.isConnected) show(page, { newEntry: false });
    })
    .catch((error) => {
      console.warn(error);
      location.assign(next);
    });
  return true;
}

// The lobby's countdown, one second at a time (the server's figure is the truth).
function tick(countdown) {
  let left = Number(countdown.dataset.seconds);
  const timer = setInterval(() => {
    if (!countdown.isConnected) return clearInterval(timer);
    left = Math.max(0, left - 1);
    countdown.textContent = String(left);
    if (left === 0) clearInterval(timer);
  }, 1000);
}

document.addEventListener("submit", async (event) => {
  const form = event.target;
  if (!(form instanceof HTMLFormElement) || !("inline" in form.dataset)) return;
  event.preventDefault();
  if (form.dataset.sending) return; // a double click sends the answer once
  form.dataset.sending = "yes";
  holdEvents(); // the page that answers follows the game from after this move
  try {
    const body = new URLSearchParams(new FormData(form, event.submitter));
    const { page, ok } = await fetchPage(form.action, body);
    show(page, { newEntry: ok }); // a refused answer (422) shows the same trial again
  } catch (error) {
    // Network trouble or a non-page answer (503 while the database restarts): post the
    // form the ordinary way, so the browser shows what the server says. Answers are
    // idempotent, so a repeat changes nothing.
    console.warn(error);
    delete form.dataset.inline;
    form.requestSubmit(event.submitter);
  }
});

// A link marked data-inline (a game round's Next) shows the next page in place, as an
// answer does: the page's event stream goes on, and nothing else is loaded again.
document.addEventListener("click", async (event) => {
  const link = event.target instanceof Element ? event.target.closest("a[data-inline]") : null;
  if (!link || event.defaultPrevented || event.button !== 0) return;
  if (event.metaKey || event.ctrlKey || event.shiftKey || event.altKey) return; // a new tab
  event.preventDefault();
  if (link.dataset.sending) return; // a double click moves on once
  link.dataset.sending = "yes";
  holdEvents();
  try {
    const { page } = await fetchPage(link.href);
    show(page, { newEntry: true, address: link.href });
  } catch (error) {
    console.warn(error);
    location.assign(link.href);
  }
});

window.addEventListener("popstate", (event) => {
  if (event.state && event.state.study) showCurrent();
});

window.addEventListener("pageshow", (event) => {
  if (event.persisted) showCurrent();
});

// A participant page opened afresh (not a reload, which keeps its history state) gets one
// more entry of its own, so that Back from the first page (the consent page) stays too.
// (Chrome's Back button skips an entry added before the participant touched the page; a
// click, tap or key press on it makes the entry count again.) A page reached by a link of
// the study (a feedback page's Next) has the study's page behind it already: Back shows it.
const fromStudy = document.referrer.startsWith(`${location.origin}/p/`);
if (document.querySelector("main form[data-inline]") && history.state === null && !fromStudy) {
  history.replaceState({ study: "first" }, "");
  history.pushState({ study: "page" }, "");
}

keepLabels(document.querySelector("main"));
countCharacters(document.querySelector("main"));
followLive(document.querySelector("main"));
