import assert from "node:assert/strict";
import { after, before, describe, test } from "node:test";

import {
  Service,
  ServiceError,
  baseUrl,
  resolveCandidates,
  retryWait,
  screenOrder,
} from "../src/service.js";
import { listing, standIn } from "./standin.js";

describe("baseUrl", () => {
  test("drops trailing slashes", () => {
    assert.equal(baseUrl("https://study.example.org//"), "https://study.example.org");
  });
  test("refuses what is not an http(s) address, with a sentence", () => {
    assert.throws(() => baseUrl("study.example.org"), /service_url must be the protocomm service's address/);
    assert.throws(() => baseUrl(undefined), ServiceError);
  });
});

describe("retryWait", () => {
  const answer = (headers) => new Response("{}", { status: 503, headers });
  test("takes the service's Retry-After, in seconds", () => {
    assert.equal(retryWait(answer({ "retry-after": "5" }), 0), 5000);
  });
  test("backs off, doubling, without one", () => {
    assert.deepEqual([0, 1, 2].map((a) => retryWait(answer({}), a)), [500, 1000, 2000]);
  });
  test("never waits more than 10 s", () => {
    assert.equal(retryWait(answer({ "retry-after": "3600" }), 0), 10000);
  });
});

describe("screenOrder", () => {
  test("is a permutation, and the identity without shuffling", () => {
    assert.deepEqual(screenOrder(4, false), [0, 1, 2, 3]);
    const order = screenOrder(6, true, () => 0.3);
    assert.deepEqual([...order].sort(), [0, 1, 2, 3, 4, 5]);
    assert.notDeepEqual(order, [0, 1, 2, 3, 4, 5]);
  });
});

describe("Service against a stand-in", () => {
  let api;
  let busy = 0;
  before(async () => {
    api = await standIn({
      "GET /api/v1/teams": () => (busy-- > 0 ? [503, { detail: "briefly unavailable" }, { "retry-after": "1" }] : [200, []]),
      "POST /api/v1/embed": () => [422, { detail: "caption is empty: send a short description", errors: [] }],
      "GET /api/v1/images": listing(["test-00024", "test-00025", "test-00026"]),
    });
  });
  after(() => api.close());

  test("sends the key as a bearer token and never cookies", async () => {
    const service = new Service(api.url, "pc_abc_secret");
    await service.get("/api/v1/teams");
    assert.equal(api.seen.at(-1).headers.authorization, "Bearer pc_abc_secret");
  });

  test("retries a 503 after its Retry-After", async () => {
    const waits = [];
    const service = new Service(api.url, null, { sleep: async (ms) => waits.push(ms) });
    busy = 2;
    assert.deepEqual(await service.get("/api/v1/teams"), []);
    assert.deepEqual(waits, [1000, 1000]);
  });

  test("gives up on a lasting 503 with the service's sentence", async () => {
    const service = new Service(api.url, null, { sleep: async () => {} });
    busy = 10;
    await assert.rejects(service.get("/api/v1/teams"), (e) => e.status === 503 && e.message === "briefly unavailable");
    busy = 0;
  });

  test("a 4xx carries the service's sentence and is not retried", async () => {
    const before = api.seen.length;
    const service = new Service(api.url);
    await assert.rejects(service.post("/api/v1/embed", { texts: [""] }), {
      name: "ServiceError",
      status: 422,
      message: "caption is empty: send a short description",
    });
    assert.equal(api.seen.length, before + 1);
  });

  test("a service that cannot be reached says what to check", async () => {
    const service = new Service("http://127.0.0.1:9");
    await assert.rejects(service.get("/api/v1/teams"), /could not be reached .*PROTOCOMM_CORS_ORIGINS/);
  });

  test("class names become different pictures of the class; ids stay", async () => {
    const service = new Service(api.url);
    const ids = await resolveCandidates(service, ["cat", "test-00024", "cat"], "test", () => 0);
    assert.equal(ids[1], "test-00024");
    assert.equal(new Set(ids).size, 3);
    const listings = api.seen.filter((r) => r.path === "/api/v1/images");
    assert.equal(listings.length, 1, "a class's listing is fetched once");
    assert.match(listings[0].url, /class=cat&split=test&limit=200/);
  });

  test("too few candidates is refused", async () => {
    await assert.rejects(resolveCandidates(new Service(api.url), ["cat"], "test"), /at least two/);
  });
});
