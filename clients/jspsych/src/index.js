/**
 * jsPsych 8 trials played with a protocomm agent team.
 *
 * - `ProtocommCaptionPlugin` (`jsPsychProtocommCaption` in the browser build): the
 *   participant types a caption for the marked picture among k; the team's listener picks
 *   one (`POST /api/v1/listener/choose`).
 * - `ProtocommTokenPlugin` (`jsPsychProtocommToken`): the team's speaker talks about one
 *   of k pictures, its token is drawn on a map of its class tokens, and the participant
 *   picks the picture it means (`POST /api/v1/speaker/map`).
 *
 * Both write their data to jsPsych's own data store (`finishTrial`), so a lab's saving
 * (JATOS, Pavlovia, its own server) keeps working. A service error ends the trial after a
 * "Continue" with the sentence in `error`; a caption the listener cannot read (422) is
 * shown under the box for the participant to change.
 */

import { ParameterType } from "jspsych";

import { ServiceError, Service, resolveCandidates, screenOrder } from "./service.js";
import { addStyle, element, pictures, showProblem } from "./view.js";

export { ServiceError, Service, resolveCandidates, screenOrder } from "./service.js";

const VERSION = "0.1.0";

/** The parameters both trials take: where the agent is, which team, which pictures. */
const SHARED_PARAMETERS = {
  /** The protocomm service's address, e.g. "https://study.example.org". */
  service_url: { type: ParameterType.STRING, default: undefined },
  /** An API key (a browser key for this page's origin); null when the API is open. */
  key: { type: ParameterType.STRING, default: null },
  /** The candidates: image ids ("test-00042") or class names ("cat": a random picture). */
  candidates: { type: ParameterType.STRING, array: true, default: undefined },
  /** Index in `candidates` of the target picture. */
  target: { type: ParameterType.INT, default: 0 },
  /** The split a class name's pictures come from. */
  split: { type: ParameterType.STRING, default: "test" },
  /** Show the candidates in a random order (jsPsych.randomization.setSeed seeds it). */
  shuffle: { type: ParameterType.BOOL, default: true },
  /** After the answer, show whether the pick was right. */
  feedback: { type: ParameterType.BOOL, default: true },
  /** How long the feedback stays, in ms. */
  feedback_duration: { type: ParameterType.INT, default: 2000 },
  /** Width and height of each picture in px (CIFAR-10 pictures are 32 px). */
  image_size: { type: ParameterType.INT, default: 128 },
  /** HTML above the pictures. */
  prompt: { type: ParameterType.HTML_STRING, default: null },
};

/** The data both trials record. */
const SHARED_DATA = {
  /** The candidates' image ids in screen order. */
  candidates: { type: ParameterType.STRING, array: true },
  /** The target's image id. */
  target: { type: ParameterType.STRING },
  /** The target's screen position (0-based). */
  target_index: { type: ParameterType.INT },
  /** The team that played. */
  team: { type: ParameterType.STRING },
  /** Whether the pick was the target (null when the trial failed). */
  correct: { type: ParameterType.BOOL },
  /** ms from the pictures' display to the participant's answer. */
  rt: { type: ParameterType.INT },
  /** Why the trial could not be played, or null. */
  error: { type: ParameterType.STRING },
};

const CAPTION_INFO = {
  name: "protocomm-caption",
  version: VERSION,
  parameters: {
    ...SHARED_PARAMETERS,
    /** A team whose listener reads language; null: the service's default listener. */
    team: { type: ParameterType.STRING, default: null },
    prompt: {
      type: ParameterType.HTML_STRING,
      default: "<p>Describe the <strong>marked</strong> picture so that your partner can pick it out.</p>",
    },
    /** The send button's label. */
    button_label: { type: ParameterType.STRING, default: "Send" },
    /** Longest caption the box takes (the service's own limit is 500 characters). */
    max_length: { type: ParameterType.INT, default: 200 },
  },
  data: {
    ...SHARED_DATA,
    /** What the participant typed. */
    caption: { type: ParameterType.STRING },
    /** The listener's pick: an image id and its screen position. */
    choice: { type: ParameterType.STRING },
    choice_index: { type: ParameterType.INT },
    /** The listener's probability of each candidate, in screen order. */
    probabilities: { type: ParameterType.FLOAT, array: true },
    /** The caption's 3-D language token, as the listener read it. */
    token: { type: ParameterType.FLOAT, array: true },
    /** Captions the listener refused (422), with the service's sentence. */
    refused: { type: ParameterType.COMPLEX, array: true },
    /** ms the service took to answer. */
    agent_ms: { type: ParameterType.INT },
  },
};

const TOKEN_INFO = {
  name: "protocomm-token",
  version: VERSION,
  parameters: {
    ...SHARED_PARAMETERS,
    /** A team that speaks 2-D tokens, or "baseline" (the paper's Sentence-BERT-PCA tokens). */
    team: { type: ParameterType.STRING, default: undefined },
    prompt: {
      type: ParameterType.HTML_STRING,
      default:
        "<p>Your partner described one of these pictures with the <strong>?</strong> on the map. " +
        "Click the picture it means.</p>",
    },
  },
  data: {
    ...SHARED_DATA,
    /** The participant's pick: an image id and its screen position. */
    response: { type: ParameterType.STRING },
    response_index: { type: ParameterType.INT },
    /** The speaker's 2-D token (the map's "?"). */
    token: { type: ParameterType.FLOAT, array: true },
    /** The map's labeled points: class -> 2-D token. */
    labeled: { type: ParameterType.OBJECT },
  },
};

/** What both trials do before the participant answers: pictures, order, images. */
async function setUp(trial, random) {
  const service = new Service(trial.service_url, trial.key);
  const ids = await resolveCandidates(service, trial.candidates, trial.split, random);
  if (!Number.isInteger(trial.target) || trial.target < 0 || trial.target >= ids.length) {
    throw new ServiceError(`target is an index in candidates: 0 to ${ids.length - 1}, got ${trial.target}`);
  }
  const order = screenOrder(ids.length, trial.shuffle, random);
  const shown = order.map((i) => ids[i]);
  const targetIndex = order.indexOf(trial.target);
  const urls = await Promise.all(shown.map((id) => service.imageUrl(id)));
  return { service, shown, targetIndex, urls };
}

/** Run `play`; a failure shows its sentence and ends the trial with it in `error`. */
function runTrial(plugin, display, data, play) {
  addStyle(display.ownerDocument);
  display.replaceChildren(element(display.ownerDocument, "p", { class: "protocomm-status" }, ["Loading…"]));
  play().catch((error) => {
    const message = error instanceof ServiceError ? error.message : `the trial failed: ${error}`;
    showProblem(display, message, () => plugin.jsPsych.finishTrial({ ...data, error: message }));
  });
}

/** Resolve after `ms` on jsPsych's clock (cleared when the trial ends). */
function pause(plugin, ms) {
  return new Promise((resolve) => plugin.jsPsych.pluginAPI.setTimeout(resolve, ms));
}

function releaseImages(urls) {
  for (const url of urls) URL.revokeObjectURL(url);
}

export class ProtocommCaptionPlugin {
  static info = CAPTION_INFO;

  constructor(jsPsych) {
    this.jsPsych = jsPsych;
  }

  trial(display_element, trial) {
    const data = {
      caption: null, candidates: null, target: null, target_index: null, choice: null,
      choice_index: null, probabilities: null, token: null, team: trial.team, correct: null,
      rt: null, agent_ms: null, refused: [], error: null,
    }; // prettier-ignore
    runTrial(this, display_element, data, () => this.play(display_element, trial, data));
  }

  async play(display, trial, data) {
    const doc = display.ownerDocument;
    const { service, shown, targetIndex, urls } = await setUp(trial, Math.random);
    Object.assign(data, { candidates: shown, target: shown[targetIndex], target_index: targetIndex });
    const { row, items } = pictures(doc, urls, trial.image_size, { clickable: false, target: targetIndex });
    const box = element(doc, "input", {
      type: "text",
      class: "protocomm-caption",
      maxlength: String(trial.max_length),
      autocomplete: "off",
      "aria-label": "your description of the marked picture",
    });
    const send = element(doc, "button", { type: "submit", class: "jspsych-btn" }, [trial.button_label]);
    const status = element(doc, "p", { class: "protocomm-status", "aria-live": "polite" });
    const form = element(doc, "form", { class: "protocomm-form" }, [box, " ", send]);
    const prompt = element(doc, "div", { class: "protocomm-prompt" });
    prompt.innerHTML = trial.prompt ?? "";
    display.replaceChildren(element(doc, "div", { class: "protocomm-trial" }, [prompt, row, form, status]));
    box.focus();
    const shownAt = performance.now();
    let answer;
    while (!answer) {
      const caption = await submitted(form, box, status);
      data.caption = caption;
      data.rt = Math.round(performance.now() - shownAt);
      box.disabled = send.disabled = true;
      status.className = "protocomm-status";
      status.textContent = "Your partner is choosing…";
      const asked = performance.now();
      try {
        answer = await service.post("/api/v1/listener/choose", {
          caption,
          image_ids: shown,
          team: trial.team,
        });
      } catch (error) {
        if (!(error instanceof ServiceError) || error.status !== 422) throw error;
        data.refused.push({ caption, detail: error.message });
        status.className = "protocomm-status protocomm-problem";
        status.textContent = error.message;
        box.disabled = send.disabled = false;
        box.focus();
        continue;
      }
      data.agent_ms = Math.round(performance.now() - asked);
    }
    const choiceIndex = shown.indexOf(answer.choice);
    Object.assign(data, {
      choice: answer.choice,
      choice_index: choiceIndex,
      probabilities: answer.probabilities,
      token: answer.token,
      team: answer.team,
      correct: choiceIndex === targetIndex,
    });
    if (trial.feedback) {
      items[choiceIndex].classList.add(data.correct ? "protocomm-right" : "protocomm-wrong", "protocomm-chosen");
      status.className = "protocomm-status protocomm-feedback";
      status.textContent = data.correct
        ? "Your partner picked the marked picture: well done!"
        : "Your partner picked another picture.";
      await pause(this, trial.feedback_duration);
    }
    releaseImages(urls);
    this.jsPsych.finishTrial(data);
  }
}

/** The caption typed when the form is sent (not empty once trimmed). */
function submitted(form, box, status) {
  return new Promise((resolve) => {
    const onSubmit = (event) => {
      event.preventDefault();
      const caption = box.value.trim();
      if (!caption) {
        status.className = "protocomm-status protocomm-problem";
        status.textContent = "Type a few words about the marked picture first.";
        return;
      }
      form.removeEventListener("submit", onSubmit);
      resolve(caption);
    };
    form.addEventListener("submit", onSubmit);
  });
}

export class ProtocommTokenPlugin {
  static info = TOKEN_INFO;

  constructor(jsPsych) {
    this.jsPsych = jsPsych;
  }

  trial(display_element, trial) {
    const data = {
      candidates: null, target: null, target_index: null, response: null, response_index: null,
      token: null, labeled: null, team: trial.team, correct: null, rt: null, error: null,
    }; // prettier-ignore
    runTrial(this, display_element, data, () => this.play(display_element, trial, data));
  }

  async play(display, trial, data) {
    const doc = display.ownerDocument;
    const { service, shown, targetIndex, urls } = await setUp(trial, Math.random);
    Object.assign(data, { candidates: shown, target: shown[targetIndex], target_index: targetIndex });
    const drawn = await service.post("/api/v1/speaker/map", {
      team: trial.team,
      image_ids: shown,
      target: targetIndex,
    });
    Object.assign(data, { token: drawn.token, labeled: drawn.labeled, team: drawn.team });
    const map = element(doc, "div", { class: "protocomm-map" });
    map.innerHTML = drawn.svg; // the service's drawing; its labels are escaped there
    const { row, items } = pictures(doc, urls, trial.image_size, { clickable: true });
    const status = element(doc, "p", { class: "protocomm-status", "aria-live": "polite" });
    const prompt = element(doc, "div", { class: "protocomm-prompt" });
    prompt.innerHTML = trial.prompt ?? "";
    display.replaceChildren(element(doc, "div", { class: "protocomm-trial" }, [prompt, map, row, status]));
    const shownAt = performance.now();
    const picked = await new Promise((resolve) => {
      for (const item of items) {
        item.addEventListener("click", () => resolve(Number(item.dataset.index)), { once: true });
      }
    });
    for (const item of items) item.disabled = true;
    Object.assign(data, {
      rt: Math.round(performance.now() - shownAt),
      response: shown[picked],
      response_index: picked,
      correct: picked === targetIndex,
    });
    if (trial.feedback) {
      items[picked].classList.add(data.correct ? "protocomm-right" : "protocomm-wrong");
      if (!data.correct) items[targetIndex].classList.add("protocomm-right");
      status.className = "protocomm-status protocomm-feedback";
      status.textContent = data.correct
        ? "Right: that is the picture your partner meant."
        : "Not that one: your partner meant the picture outlined in green.";
      await pause(this, trial.feedback_duration);
    }
    releaseImages(urls);
    this.jsPsych.finishTrial(data);
  }
}
