// A stand-in for the protocomm HTTP API on a local port, for the unit tests: it answers
// the few calls the trials make as the service does (same paths, bodies and errors) and
// records what it was sent. The real service is exercised by the browser test
// (tests/browser/test_jspsych.py).
import http from "node:http";

/** A 1x1 PNG. */
export const PNG = Buffer.from(
  "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg==",
  "base64",
);

/**
 * Start a stand-in; `routes` maps "METHOD /path" to (body, request) => [status, json, headers].
 * @returns {Promise<{url: string, seen: object[], close: () => Promise<void>}>}
 */
export async function standIn(routes) {
  const seen = [];
  const server = http.createServer((request, response) => {
    let raw = "";
    request.on("data", (chunk) => (raw += chunk));
    request.on("end", () => {
      const path = request.url.split("?")[0];
      const body = raw ? JSON.parse(raw) : undefined;
      seen.push({ method: request.method, url: request.url, path, body, headers: request.headers });
      if (request.method === "GET" && path.startsWith("/images/")) {
        response.writeHead(200, { "content-type": "image/png" });
        response.end(PNG);
        return;
      }
      const route = routes[`${request.method} ${path}`];
      const [status, json, headers] = route ? route(body, request) : [404, { detail: `no route ${path}` }];
      response.writeHead(status, { "content-type": "application/json", ...(headers ?? {}) });
      response.end(JSON.stringify(json));
    });
  });
  await new Promise((resolve) => server.listen(0, "127.0.0.1", resolve));
  const { port } = server.address();
  return {
    url: `http://127.0.0.1:${port}`,
    seen,
    close: () => new Promise((resolve) => server.close(resolve)),
  };
}

/** The images listing the service answers for `class=NAME`: ids of that class. */
export function listing(ids) {
  return () => [200, { images: ids.map((id) => ({ id, class: "cat", url: `/images/${id}.png` })) }];
}
