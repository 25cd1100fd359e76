/* Talking to the participant API, shared by the labelling page and the study's other pages:
 * one request with a time limit, the retry loop (network errors and busy answers are tried
 * again, waiting Retry-After or a growing delay), and the error body read as {status, code}.
 *
 * Pages branch on an error's `code` (the server's list is in docs/api.md, "Error codes"), never
 * on its message, which is for people and may change.
 */

export const RETRY_MIN_MS = 500;
export const RETRY_MAX_MS = 10000;
export const REQUEST_TIMEOUT_MS = 15000;

export const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
export const backoff = (delay) => Math.min(delay * 2, RETRY_MAX_MS);
/** Statuses that mean "not done, try the same request again". */
export const retryable = (status) => status >= 500 || status === 429 || status === 408;

/** An error answer of the API: its status, its code and its message. */
export class ApiError extends Error {
  constructor(status, code, detail, fields = null) {
    super(detail);
    this.status = status;
    this.code = code;
    this.fields = fields;
  }
}

/** Milliseconds a Retry-After header asks for (seconds or an HTTP date), else `fallback`;
 * never more than half a minute. */
export function retryAfterMs(response, fallback) {
  const value = response.headers.get("Retry-After");
  let ms = fallback;
  if (value && value.trim() !== "") {
    const seconds = Number(value);
    if (Number.isFinite(seconds) && seconds >= 0) ms = seconds * 1000;
    else if (!Number.isNaN(Date.parse(value))) ms = Math.max(0, Date.parse(value) - Date.now());
  }
  return Math.min(ms, 30000);
}

/** The ApiError an error response carries ({detail, code}); a body that is not the API's
 * (a proxy's page, say) gives code "" and the HTTP status as its message. */
export async function readError(response) {
  let body = null;
  try {
    body = await response.json();
  } catch {
    // not JSON
  }
  const code = body && typeof body.code === "string" ? body.code : "";
  let detail = `HTTP ${response.status}`;
  if (body && typeof body.detail === "string") detail = body.detail;
  else if (body && Array.isArray(body.detail)) detail = body.detail.map((d) => (d && d.msg) || String(d)).join("; ");
  const fields = body && body.fields && typeof body.fields === "object" ? body.fields : null;
  return new ApiError(response.status, code, detail, fields);
}

/** One request to `url`, JSON in and out, given up after REQUEST_TIMEOUT_MS. Rejects on a
 * network error (or the time limit), resolves with the Response whatever its status. */
export async function send(url, method = "GET", body = undefined, { keepalive = false } = {}) {
  const controller = new AbortController();
  const timer = setTimeout(() => controller.abort(), REQUEST_TIMEOUT_MS);
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  try {
    return await fetch(url, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
      cache: "no-store",
      credentials: "same-origin",
      keepalive,
      signal: controller.signal,
    });
  } finally {
    clearTimeout(timer);
  }
}

/**
 * Call `attempt()` (which sends one request) until the server answers, and resolve with that
 * Response: a network error, or a status `retryStatus` accepts (5xx, 408, 429 by default), is
 * tried again after Retry-After or a growing delay, `attempts` times at most; then it resolves
 * with the last busy answer, or null if the network gave none. Null too when `stop()` says the
 * answer is no longer wanted. `onRetry(response)` (null: the network) is told before each wait,
 * `onAnswer()` once an answer comes.
 */
export async function untilAnswered(
  attempt,
  {
    attempts = Infinity,
    retryNetwork = true,
    retryStatus = retryable,
    onRetry = () => {},
    onAnswer = () => {},
    stop = () => false,
  } = {},
) {
  let last = null;
  for (let n = 1, delay = RETRY_MIN_MS; n <= attempts; n++, delay = backoff(delay)) {
    if (stop()) return null;
    let response;
    try {
      response = await attempt();
    } catch (err) {
      if (!retryNetwork) throw err;
      response = null;
    }
    if (stop()) return null;
    if (response && !retryStatus(response.status)) {
      onAnswer();
      return response;
    }
    last = response;
    if (n >= attempts) break;
    onRetry(response);
    await sleep(response ? retryAfterMs(response, delay) : delay);
  }
  return last;
}
