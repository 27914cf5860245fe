// Both trial types run by the real jsPsych 8 in jsdom, against the API stand-in: what
// they send, what they show, and the data they leave in jsPsych's data store.
import assert from "node:assert/strict";
import { after, before, beforeEach, describe, test } from "node:test";

import { JSDOM } from "jsdom";

import { listing, standIn } from "./standin.js";

const dom = new JSDOM("<!doctype html><html><head></head><body></body></html>", { pretendToBeVisual: true });
for (const name of ["window", "document", "navigator", "Element", "HTMLElement", "Event", "KeyboardEvent", "MouseEvent", "Node", "requestAnimationFrame"]) {
  Object.defineProperty(globalThis, name, { value: dom.window[name], configurable: true, writable: true });
}
const { initJsPsych } = await import("jspsych");
const { ProtocommCaptionPlugin, ProtocommTokenPlugin } = await import("../src/index.js");

const CATS = ["test-00024", "test-00025"];
const SVG = '<svg xmlns="http://www.w3.org/2000/svg" class="space"><text class="label">dog &amp; co</text><circle class="new"/></svg>';

let api;
let choose;
before(async () => {
  api = await standIn({
    "GET /api/v1/images": listing(CATS),
    "POST /api/v1/listener/choose": (body) => choose(body),
    "POST /api/v1/speaker/map": (body) => [200, { team: body.team, token: [0.1, -0.2], labeled: { dog: [0.5, 0.5] }, svg: SVG, pca_version: "v1" }],
  });
});
after(() => api.close());
beforeEach(() => {
  api.seen.length = 0;
  document.body.replaceChildren();
});

/** Run one trial; `act(display)` plays the participant's part once the pictures show. */
async function run(trial, act) {
  const display = document.createElement("div");
  document.body.append(display);
  const jsPsych = initJsPsych({ display_element: display });
  const done = jsPsych.run([{ service_url: api.url, feedback_duration: 10, ...trial }]);
  await until(() => display.querySelector(".protocomm-pictures, .protocomm-problem"));
  await act(display);
  await done;
  return jsPsych.data.get().values()[0];
}

async function until(found, ms = 3000) {
  const end = Date.now() + ms;
  while (!found()) {
    if (Date.now() > end) throw new Error(`timed out: ${document.body.innerHTML.slice(0, 400)}`);
    await new Promise((resolve) => setTimeout(resolve, 5));
  }
  return found();
}

function typeAndSend(display, text) {
  display.querySelector(".protocomm-caption").value = text;
  display.querySelector("form").dispatchEvent(new dom.window.Event("submit", { cancelable: true }));
}

describe("the caption trial", () => {
  test("sends the caption and the screen order, and records the listener's answer", async () => {
    choose = (body) => [200, { choice: body.image_ids[1], probabilities: [0.2, 0.7, 0.1], token: [1, 2, 3], team: "teams/t" }];
    const data = await run(
      { type: ProtocommCaptionPlugin, key: "pc_k_s", team: "teams/t", candidates: ["test-00050", "cat", "test-00070"], target: 1 },
      (display) => {
        assert.equal(display.querySelectorAll(".protocomm-picture").length, 3);
        assert.equal(display.querySelectorAll(".protocomm-target").length, 1);
        typeAndSend(display, "  a grey cat ");
      },
    );
    const sent = api.seen.find((r) => r.path === "/api/v1/listener/choose");
    assert.equal(sent.headers.authorization, "Bearer pc_k_s");
    assert.deepEqual(sent.body, { caption: "a grey cat", image_ids: data.candidates, team: "teams/t" });
    assert.equal(data.candidates.length, 3);
    assert.ok(CATS.includes(data.target), "the target, a class name, became a cat picture");
    assert.equal(data.candidates[data.target_index], data.target);
    assert.equal(data.choice, data.candidates[1]);
    assert.equal(data.choice_index, 1);
    assert.equal(data.correct, data.target_index === 1);
    assert.deepEqual(data.probabilities, [0.2, 0.7, 0.1]);
    assert.deepEqual(data.token, [1, 2, 3]);
    assert.equal(data.team, "teams/t");
    assert.equal(data.caption, "a grey cat");
    assert.equal(data.error, null);
    assert.ok(data.rt >= 0 && data.agent_ms >= 0);
    assert.equal(api.seen.filter((r) => r.path.startsWith("/images/")).length, 3);
  });

  test("a caption the listener refuses is shown and can be changed", async () => {
    let calls = 0;
    choose = (body) =>
      calls++ === 0
        ? [422, { detail: "the hand-crafted embedder knows only the ten label words", errors: [] }]
        : [200, { choice: body.image_ids[0], probabilities: [0.9, 0.1], token: [0, 0, 0], team: "teams/h" }];
    const data = await run(
      { type: ProtocommCaptionPlugin, candidates: ["test-00001", "test-00002"], shuffle: false, feedback: false },
      async (display) => {
        typeAndSend(display, "fluffy");
        const problem = await until(() => display.querySelector(".protocomm-status.protocomm-problem"));
        assert.match(problem.textContent, /knows only the ten label words/);
        typeAndSend(display, "cat");
      },
    );
    assert.equal(data.caption, "cat");
    assert.deepEqual(data.refused, [{ caption: "fluffy", detail: "the hand-crafted embedder knows only the ten label words" }]);
    assert.equal(data.correct, true);
  });

  test("an empty caption is not sent", async () => {
    choose = (body) => [200, { choice: body.image_ids[0], probabilities: [1, 0], token: [0, 0, 0], team: "t" }];
    await run({ type: ProtocommCaptionPlugin, candidates: ["test-00001", "test-00002"], feedback: false }, async (display) => {
      typeAndSend(display, "   ");
      assert.match(display.querySelector(".protocomm-status").textContent, /Type a few words/);
      typeAndSend(display, "x");
    });
    assert.equal(api.seen.filter((r) => r.path === "/api/v1/listener/choose").length, 1);
  });

  test("a service error ends the trial after Continue, with its sentence", async () => {
    choose = () => [401, { detail: "this API needs a key" }];
    const data = await run({ type: ProtocommCaptionPlugin, candidates: ["test-00001", "test-00002"] }, async (display) => {
      typeAndSend(display, "a cat");
      const button = await until(() => display.querySelector(".protocomm-problem + button"));
      assert.equal(display.querySelector(".protocomm-problem").textContent, "this API needs a key");
      button.click();
    });
    assert.equal(data.error, "this API needs a key");
    assert.equal(data.correct, null);
  });

  test("a target outside the candidates is refused before anything shows", async () => {
    const data = await run({ type: ProtocommCaptionPlugin, candidates: ["test-00001", "test-00002"], target: 2 }, (display) =>
      display.querySelector("button").click(),
    );
    assert.match(data.error, /target is an index in candidates: 0 to 1, got 2/);
  });
});

describe("the token trial", () => {
  test("draws the speaker's map, takes the pick and records it", async () => {
    const data = await run(
      { type: ProtocommTokenPlugin, team: "teams/proto", candidates: ["test-00005", "test-00090"], target: 0, shuffle: false },
      (display) => {
        assert.equal(display.querySelector(".protocomm-map svg .label").textContent, "dog & co");
        display.querySelectorAll("button.protocomm-picture")[1].click();
      },
    );
    const sent = api.seen.find((r) => r.path === "/api/v1/speaker/map");
    assert.deepEqual(sent.body, { team: "teams/proto", image_ids: ["test-00005", "test-00090"], target: 0 });
    assert.deepEqual(data.candidates, ["test-00005", "test-00090"]);
    assert.equal(data.target, "test-00005");
    assert.equal(data.response, "test-00090");
    assert.equal(data.response_index, 1);
    assert.equal(data.correct, false);
    assert.deepEqual(data.token, [0.1, -0.2]);
    assert.deepEqual(data.labeled, { dog: [0.5, 0.5] });
    assert.equal(data.team, "teams/proto");
  });

  test("sends the target's screen position when shuffled", async () => {
    const data = await run(
      { type: ProtocommTokenPlugin, team: "baseline", candidates: ["test-00001", "test-00002", "test-00003", "test-00004"], target: 3, feedback: false },
      (display) => display.querySelectorAll("button.protocomm-picture")[0].click(),
    );
    const sent = api.seen.find((r) => r.path === "/api/v1/speaker/map");
    assert.equal(sent.body.image_ids[sent.body.target], "test-00004");
    assert.equal(data.target_index, sent.body.target);
    assert.equal(data.correct, data.target_index === 0);
  });
});
