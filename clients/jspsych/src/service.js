/**
 * Calls to a protocomm service from an experiment page on another origin (CORS).
 *
 * The service answers JSON; an error is `{"detail": "one sentence"}`, which becomes the
 * message of a `ServiceError`. A 503 (the service's database briefly down, or the server
 * full) is sent again after the `Retry-After` it asks for: the service stores nothing of a
 * request it answers 503. A request the browser refuses to send or read (no network, or
 * this page's origin not in the service's PROTOCOMM_CORS_ORIGINS) fails with a sentence
 * that says so.
 */

/** An answer the trial cannot use, with a sentence for the experimenter. */
export class ServiceError extends Error {
  /**
   * @param {string} message
   * @param {number | null} status the HTTP status, or null when no answer could be read
   */
  constructor(message, status = null) {
    super(message);
    this.name = "ServiceError";
    this.status = status;
  }
}

/** Statuses sent again (see the module comment). */
export const RETRY_STATUSES = new Set([503]);
/** Tries of one request in all. */
export const ATTEMPTS = 4;
/** The longest wait between two tries, in ms, whatever Retry-After asks. */
export const MAX_WAIT_MS = 10000;

/**
 * The service's base URL without a trailing slash.
 * @param {string} url
 */
export function baseUrl(url) {
  if (typeof url !== "string" || !/^https?:\/\//.test(url)) {
    throw new ServiceError(
      `service_url must be the protocomm service's address, like https://study.example.org; got ${JSON.stringify(url)}`,
    );
  }
  return url.replace(/\/+$/, "");
}

/**
 * Wait in ms before the next try: the answer's Retry-After (seconds), else 0.5 s doubling.
 * @param {Response} response
 * @param {number} attempt 0 for the first retry
 */
export function retryWait(response, attempt) {
  const asked = Number(response.headers.get("retry-after"));
  const wait = Number.isFinite(asked) && asked >= 0 && response.headers.has("retry-after")
    ? asked * 1000
    : 500 * 2 ** attempt;
  return Math.min(wait, MAX_WAIT_MS);
}

/**
 * The sentence in an error answer: the service's `detail`, else the status line.
 * @param {Response} response
 */
export async function errorDetail(response) {
  try {
    const body = await response.json();
    if (body && typeof body.detail === "string") return body.detail;
  } catch {
    // not JSON: a proxy's page
  }
  return `HTTP ${response.status} ${response.statusText}`.trim();
}

/**
 * One client for one service and key.
 */
export class Service {
  /**
   * @param {string} url the service's address
   * @param {string | null} key an API key (a browser key), or null when the API is open
   * @param {{fetch?: typeof fetch, sleep?: (ms: number) => Promise<void>}} [options]
   */
  constructor(url, key = null, options = {}) {
    this.url = baseUrl(url);
    this.key = key || null;
    this.fetch = options.fetch ?? globalThis.fetch.bind(globalThis);
    this.sleep = options.sleep ?? ((ms) => new Promise((resolve) => setTimeout(resolve, ms)));
  }

  /**
   * Send a request; the answer on success.
   * @param {"GET" | "POST"} method
   * @param {string} path e.g. "/api/v1/listener/choose"
   * @param {object} [body] sent as JSON
   * @returns {Promise<Response>}
   */
  async send(method, path, body) {
    const headers = {};
    if (this.key) headers.Authorization = `Bearer ${this.key}`;
    if (body !== undefined) headers["Content-Type"] = "application/json";
    const init = {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
      credentials: "omit", // a key, never the experimenter's cookies
      mode: "cors",
    };
    for (let attempt = 0; ; attempt++) {
      let response;
      try {
        response = await this.fetch(`${this.url}${path}`, init);
      } catch (error) {
        throw new ServiceError(
          `the protocomm service at ${this.url} could not be reached (${error.message}): ` +
            "the network failed, or this page's origin is not in the service's PROTOCOMM_CORS_ORIGINS",
        );
      }
      if (response.ok) return response;
      if (!RETRY_STATUSES.has(response.status) || attempt === ATTEMPTS - 1) {
        throw new ServiceError(await errorDetail(response), response.status);
      }
      await this.sleep(retryWait(response, attempt));
    }
  }

  /** POST a JSON body; the JSON answer. */
  async post(path, body) {
    return (await this.send("POST", path, body)).json();
  }

  /** GET; the JSON answer. */
  async get(path) {
    return (await this.send("GET", path)).json();
  }

  /**
   * An image as an object URL (fetched with the key, which an <img src> cannot send).
   * @param {string} imageId
   */
  async imageUrl(imageId) {
    const blob = await (await this.send("GET", `/images/${encodeURIComponent(imageId)}.png`)).blob();
    return URL.createObjectURL(blob);
  }

  /**
   * Ids of one class's images in a split (cached per service and class).
   * @param {string} className
   * @param {string} split
   */
  async classImages(className, split) {
    const cacheKey = `${this.url} ${split} ${className}`;
    if (!CLASS_IMAGES.has(cacheKey)) {
      const query = `class=${encodeURIComponent(className)}&split=${encodeURIComponent(split)}&limit=${CLASS_SAMPLE}`;
      const listing = this.get(`/api/v1/images?${query}`).then((body) => body.images.map((i) => i.id));
      listing.catch(() => CLASS_IMAGES.delete(cacheKey)); // a failure is not remembered
      CLASS_IMAGES.set(cacheKey, listing);
    }
    return CLASS_IMAGES.get(cacheKey);
  }
}

/** How many images of a class a class candidate is drawn from. */
export const CLASS_SAMPLE = 200;
const CLASS_IMAGES = new Map();

/** An image id as the dataset writes it ("test-00042"); anything else names a class. */
export const IMAGE_ID = /^(train|test)-\d{5}$/;

/**
 * Candidates as image ids: ids stay, each class name becomes a random image of the class
 * (never one already chosen).
 * @param {Service} service
 * @param {string[]} candidates image ids or class names
 * @param {string} split where class names' images come from
 * @param {() => number} random in [0, 1)
 */
export async function resolveCandidates(service, candidates, split, random = Math.random) {
  if (!Array.isArray(candidates) || candidates.length < 2) {
    throw new ServiceError("candidates lists at least two image ids or class names");
  }
  const taken = new Set(candidates.filter((c) => IMAGE_ID.test(c)));
  const ids = [];
  for (const candidate of candidates) {
    if (IMAGE_ID.test(candidate)) {
      ids.push(candidate);
      continue;
    }
    const pool = (await service.classImages(candidate, split)).filter((id) => !taken.has(id));
    if (pool.length === 0) {
      throw new ServiceError(`no ${split} image of class ${JSON.stringify(candidate)} is left to show`);
    }
    const id = pool[Math.floor(random() * pool.length)];
    taken.add(id);
    ids.push(id);
  }
  return ids;
}

/**
 * A random order of 0..n-1 (Fisher-Yates), or the identity when not shuffling.
 * @param {number} n
 * @param {boolean} shuffle
 * @param {() => number} random
 */
export function screenOrder(n, shuffle, random = Math.random) {
  const order = [...Array(n).keys()];
  if (!shuffle) return order;
  for (let i = n - 1; i > 0; i--) {
    const j = Math.floor(random() * (i + 1));
    [order[i], order[j]] = [order[j], order[i]];
  }
  return order;
}
