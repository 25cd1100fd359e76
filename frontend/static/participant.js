/* The participant's rating page: one clip at a time, one label per key press or tap.
 *
 * Input: #rater's data-api (this participant's API base URL) and the buttons' data-rating /
 * data-key attributes, all written by participant.html. Everything else comes from the API.
 *
 * Showing clips: two stacked <video> elements take turns. The visible one plays the current
 * clip; the next clip is loaded into the hidden one and the two swap as soon as its first frame
 * is decoded, so a clip never appears half-loaded and the old clip stays on screen until then.
 * The API serves one query at a time (the next one exists only once the current one is
 * answered), so a label is POSTed, then `next` is fetched, then its clip is loaded into the
 * hidden element and swapped in. The clip that was just replaced stays in the hidden element,
 * which makes Undo (whose query comes back next) instant.
 *
 * Labels are never lost: each carries a client-made id, is kept in localStorage until the
 * server has it, and is re-sent with the same id after network errors and 5xx (the server
 * stores a replayed id once). One action runs at a time: keys pressed while a label is being
 * sent are ignored, except Undo, which waits its turn.
 */

const RETRY_MIN_MS = 500;
const RETRY_MAX_MS = 10000;
const REQUEST_TIMEOUT_MS = 15000;
const CLIP_TIMEOUT_MS = 15000;
const CLIP_ATTEMPTS = 3;
const DEFAULT_POLL_MS = 2000;
const MAX_RESPONSE_MS = 24 * 3600 * 1000; // the API's upper bound

class HttpError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
  }
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
const backoff = (delay) => Math.min(delay * 2, RETRY_MAX_MS);

/** A label id matching ^[A-Za-z0-9_-]{8,64}$. randomUUID needs a secure context; plain
 * http on a LAN address is not one, so fall back to getRandomValues there. */
function newLabelId() {
  if (typeof crypto.randomUUID === "function") return crypto.randomUUID().replace(/-/g, "");
  const bytes = crypto.getRandomValues(new Uint8Array(16));
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}

/** Milliseconds a Retry-After header asks for (seconds or an HTTP date), else `fallback`. */
function retryAfterMs(response, fallback) {
  const value = response.headers.get("Retry-After");
  if (value) {
    const seconds = Number(value);
    if (Number.isFinite(seconds) && seconds >= 0) return seconds * 1000;
    const date = Date.parse(value);
    if (!Number.isNaN(date)) return Math.max(0, date - Date.now());
  }
  return fallback;
}

/** The `detail` of a JSON error body as one readable string. */
async function errorDetail(response) {
  try {
    const body = await response.json();
    const detail = body && body.detail;
    if (typeof detail === "string") return detail;
    if (Array.isArray(detail)) return detail.map((d) => (d && d.msg) || String(d)).join("; ");
  } catch {
    // not JSON
  }
  return `HTTP ${response.status}`;
}

const retryable = (status) => status >= 500 || status === 429 || status === 408;

/** The one pending label, kept across reloads until the server confirms it. */
class Outbox {
  constructor(key) {
    this.key = key;
  }
  load() {
    try {
      const raw = localStorage.getItem(this.key);
      return raw ? JSON.parse(raw) : null;
    } catch {
      return null;
    }
  }
  save(body) {
    try {
      localStorage.setItem(this.key, JSON.stringify(body));
    } catch {
      // storage disabled or full: the retry loop in memory still holds the label
    }
  }
  clear() {
    try {
      localStorage.removeItem(this.key);
    } catch {
      // as above
    }
  }
}

class Rater {
  constructor(root) {
    this.root = root;
    this.api = root.dataset.api;
    this.stage = root.querySelector("#stage");
    [this.front, this.back] = root.querySelectorAll("video.clip");
    this.overlayText = root.querySelector(".stage-overlay-text");
    this.counter = root.querySelector("#counter");
    this.status = root.querySelector("#status");
    this.problem = root.querySelector("#problem");
    this.rateButtons = [...root.querySelectorAll("button.rate")];
    this.undoButton = root.querySelector("#undo");
    this.skipButton = root.querySelector("#skip");
    this.outbox = new Outbox(`rbrl:pending-label:${this.api}`);

    this.phase = "loading"; // loading | ready | saving | undoing | waiting | error
    this.query = null; // {id, url, shownAtIso, playStart}
    this.busy = false; // an action is running
    this.undoQueued = false;
    this.pollTimer = 0;
    this.problemSticky = false;
    this.statusTransient = true; // the status line says "loading…"-like things to replace
    this.counterSet = false;
    this.fatal = false; // a broken link or an unsupported study: nothing more to do here

    this.keys = new Map();
    const n = this.rateButtons.length;
    this.rateButtons.forEach((button, i) => {
      const rating = Number(button.dataset.rating);
      if (button.dataset.key) this.keys.set(button.dataset.key, rating);
      // 0 = worst .. 1 = best; style.css turns it into the button's colour.
      button.style.setProperty("--grade", n > 1 ? String(i / (n - 1)) : "0.5");
      button.addEventListener("click", () => this.answer(rating, button));
    });
    this.skipButton.addEventListener("click", () => this.answer(null, this.skipButton));
    this.undoButton.addEventListener("click", () => this.requestUndo());
    document.addEventListener("keydown", (event) => this.onKey(event));
    document.addEventListener("visibilitychange", () => {
      // Poll at once when the participant comes back to a waiting page.
      if (!document.hidden && this.phase === "waiting" && !this.busy) this.run(() => this.loadNext());
    });

    for (const video of [this.front, this.back]) {
      video.muted = true;
      video.addEventListener("playing", () => this.onPlaying(video));
      // A tap on a paused clip (autoplay refused, e.g. data saver) starts it.
      video.addEventListener("click", () => {
        if (video.paused) video.play().catch(() => {});
      });
    }
    this.back.autoplay = false;
  }

  start() {
    this.refreshCounter();
    this.run(async () => {
      const pending = this.outbox.load();
      if (pending && pending.id && pending.query_id !== undefined) {
        this.say("Sending your last answer…", true);
        await this.submit(pending, null);
      }
      await this.loadNext();
    });
  }

  // --- actions -----------------------------------------------------------------------------

  /** Run one action at a time; an Undo requested meanwhile runs after it. */
  async run(task) {
    this.busy = true;
    this.clearPoll();
    this.render();
    try {
      await task();
    } catch (err) {
      console.error(err);
      this.showProblem("Something went wrong. Please reload the page; your answers are kept.", true);
      this.phase = "error";
    } finally {
      this.busy = false;
      this.render();
    }
    if (this.undoQueued && this.phase !== "error") {
      this.undoQueued = false;
      this.run(() => this.undo());
    }
  }

  /** Rate the current clip (`rating` = class index) or skip it (`rating` = null). */
  answer(rating, button) {
    if (this.busy || this.phase !== "ready" || !this.query) return; // never twice for one query
    const pressedAt = performance.now();
    const query = this.query;
    const body = { id: newLabelId(), query_id: query.id };
    if (rating === null) body.skip = true;
    else body.rating = rating;
    if (query.playStart !== null) {
      const ms = Math.round((pressedAt - query.playStart) * 10) / 10;
      body.client_shown_at = query.shownAtIso;
      if (ms >= 0 && ms <= MAX_RESPONSE_MS) body.response_ms = ms;
    }
    this.clearProblem(true);
    if (button) button.classList.add("is-chosen");
    this.run(async () => {
      this.phase = "saving";
      this.render();
      const name = rating === null ? null : this.rateButtons[rating]?.querySelector(".rate-label")?.textContent;
      await this.submit(body, name);
      await this.loadNext();
    });
  }

  requestUndo() {
    if (this.fatal) return;
    if (this.busy) {
      this.undoQueued = true;
      this.say("Undo will follow in a moment…");
      return;
    }
    this.run(() => this.undo());
  }

  /** POST a label until the server has it; a 4xx drops it with a message. */
  async submit(body, name) {
    this.outbox.save(body);
    try {
      const label = await this.postLabel(body);
      this.setCounter(label && label.labels_given);
      if (name !== null) this.say(body.skip ? "Skipped." : `Saved “${name}”.`);
    } catch (err) {
      if (!(err instanceof HttpError)) throw err;
      this.showProblem(`Your answer was not stored: ${err.message}.`, true);
    }
    this.outbox.clear();
  }

  async postLabel(body) {
    for (let delay = RETRY_MIN_MS, attempt = 1; ; delay = backoff(delay), attempt++) {
      let response;
      try {
        response = await this.send("POST", "/labels", body);
      } catch {
        this.showProblem("Connection problem — your answer is kept and will be sent again…");
        await sleep(delay);
        continue;
      }
      if (response.ok) {
        this.clearProblem();
        return response.json().catch(() => null); // 201 new, 200 a replay of this id
      }
      if (retryable(response.status)) {
        this.showProblem("The server is busy — your answer is kept and will be sent again…");
        await sleep(retryAfterMs(response, delay));
        continue;
      }
      throw new HttpError(response.status, await errorDetail(response));
    }
  }

  /** DELETE the last label. Not retried by itself: a repeated DELETE would undo two labels. */
  async undo() {
    this.phase = "undoing";
    this.clearProblem(true);
    this.render();
    let response = null;
    try {
      response = await this.send("DELETE", "/labels/last");
    } catch {
      this.showProblem("Could not undo because of a connection problem. Press Undo to try again.", true);
    }
    if (response && response.ok) {
      const label = await response.json().catch(() => null);
      this.setCounter(label && label.labels_given);
      this.say(label && label.skipped ? "Skip undone. Here is that clip again." : "Undone. Rate this clip again.");
    } else if (response && response.status === 404) {
      this.say("There is nothing to undo.");
    } else if (response) {
      this.showProblem(`Could not undo: ${await errorDetail(response)}.`, true);
    }
    await this.loadNext(); // shows the undone query, or stays on the current one
  }

  /** Ask for the query to show; show it, or wait when none is ready. */
  async loadNext() {
    for (let delay = RETRY_MIN_MS; ; delay = backoff(delay)) {
      let response;
      try {
        response = await this.send("GET", "/next");
      } catch {
        this.showProblem("Connection problem — trying again…");
        await sleep(delay);
        continue;
      }
      if (response.status === 204) {
        this.clearProblem();
        this.showWaiting(retryAfterMs(response, DEFAULT_POLL_MS));
        return;
      }
      if (response.ok) {
        let query;
        try {
          query = await response.json();
        } catch {
          await sleep(delay);
          continue;
        }
        this.clearProblem();
        await this.show(query);
        return;
      }
      if (retryable(response.status)) {
        this.showProblem("The server is busy — trying again…");
        await sleep(retryAfterMs(response, delay));
        continue;
      }
      const detail = await errorDetail(response);
      this.fail(response.status === 404 ? `This link does not work (${detail}).` : `Cannot load a clip: ${detail}.`);
      return;
    }
  }

  fail(message) {
    this.fatal = true;
    this.phase = "error";
    this.query = null;
    this.setQueryId("");
    this.stage.classList.add("is-empty");
    this.overlayText.textContent = "";
    this.showProblem(message, true);
    this.say("");
  }

  // --- clips -------------------------------------------------------------------------------

  async show(next) {
    this.setCounter(next.labels_given);
    if (next.kind !== "rating" || !Array.isArray(next.clips) || next.clips.length === 0) {
      this.fail("This page can only show clips to rate, and this study asks something else.");
      return;
    }
    const url = next.clips[0].url;
    if (this.query && this.query.id === next.query_id && this.query.url === url) {
      this.phase = "ready"; // the same query again: keep it playing as it is
      return;
    }
    this.phase = "loading";
    this.render();
    const loaded = await this.prepare(this.back, url);
    this.swap(next.query_id, url);
    if (!loaded) this.showProblem("This clip could not be loaded. Press S to skip it.", true);
  }

  /** Load `url` into the hidden element until its first frame is decoded; true when it is. */
  async prepare(video, url) {
    if (video.dataset.clipUrl === url && video.readyState >= HTMLMediaElement.HAVE_CURRENT_DATA && !video.error) {
      return true; // already there, e.g. the clip an Undo brings back
    }
    for (let attempt = 1, delay = RETRY_MIN_MS; attempt <= CLIP_ATTEMPTS; attempt++, delay = backoff(delay)) {
      video.dataset.clipUrl = url;
      if (await this.loadInto(video, url)) return true;
      if (attempt < CLIP_ATTEMPTS) await sleep(delay);
    }
    return false;
  }

  loadInto(video, url) {
    return new Promise((resolve) => {
      const done = (ok) => {
        clearTimeout(timer);
        video.removeEventListener("loadeddata", onData);
        video.removeEventListener("error", onError);
        resolve(ok);
      };
      const onData = () => done(true);
      const onError = () => done(false);
      const timer = setTimeout(() => done(false), CLIP_TIMEOUT_MS);
      video.addEventListener("loadeddata", onData);
      video.addEventListener("error", onError);
      video.autoplay = false;
      video.src = url;
      video.load();
    });
  }

  /** Make the hidden element, which holds `url`, the visible one and start it. */
  swap(queryId, url) {
    const incoming = this.back;
    const outgoing = this.front;
    this.front = incoming;
    this.back = outgoing;

    outgoing.pause();
    outgoing.autoplay = false;
    outgoing.classList.remove("is-active");
    outgoing.setAttribute("aria-hidden", "true");
    outgoing.removeAttribute("aria-label");
    delete outgoing.dataset.queryId;

    this.query = { id: queryId, url, shownAtIso: null, playStart: null };
    incoming.classList.add("is-active");
    incoming.removeAttribute("aria-hidden");
    incoming.setAttribute("aria-label", "Clip of the robot to rate");
    incoming.autoplay = true;
    this.setQueryId(String(queryId));
    if (incoming.currentTime !== 0) incoming.currentTime = 0;
    incoming.play().catch(() => {
      if (!incoming.error && this.front === incoming) this.say("Tap the clip to play it.");
    });
    if (this.statusTransient) this.say("Rate this clip.");

    this.stage.classList.remove("is-empty");
    for (const button of this.root.querySelectorAll(".is-chosen")) button.classList.remove("is-chosen");
    this.phase = "ready";
  }

  /** The moment a clip starts playing is when the participant first sees it move. */
  onPlaying(video) {
    const query = this.query;
    if (video !== this.front || !query || query.playStart !== null) return;
    query.playStart = performance.now();
    query.shownAtIso = new Date().toISOString();
  }

  showWaiting(pollMs) {
    this.query = null;
    this.setQueryId("");
    this.front.pause();
    this.stage.classList.add("is-empty");
    this.overlayText.textContent = "Preparing the next clip…";
    this.say("Preparing the next clip…", true);
    for (const button of this.root.querySelectorAll(".is-chosen")) button.classList.remove("is-chosen");
    this.phase = "waiting";
    this.schedulePoll(pollMs);
  }

  schedulePoll(ms) {
    this.clearPoll();
    this.pollTimer = setTimeout(() => {
      this.pollTimer = 0;
      if (!this.busy) this.run(() => this.loadNext());
    }, ms);
  }

  clearPoll() {
    if (this.pollTimer) clearTimeout(this.pollTimer);
    this.pollTimer = 0;
  }

  // --- input -------------------------------------------------------------------------------

  onKey(event) {
    if (event.defaultPrevented || event.altKey || event.ctrlKey || event.metaKey || event.isComposing) return;
    const target = event.target;
    if (target instanceof HTMLElement && (target.isContentEditable || /^(INPUT|TEXTAREA|SELECT)$/.test(target.tagName))) {
      return;
    }
    if (event.key === "Backspace") {
      event.preventDefault();
      if (!event.repeat) this.requestUndo();
      return;
    }
    const rating = this.keys.get(event.key);
    if (rating !== undefined) {
      event.preventDefault();
      if (!event.repeat) this.answer(rating, this.rateButtons[rating]);
    } else if (event.key === "s" || event.key === "S") {
      event.preventDefault();
      if (!event.repeat) this.answer(null, this.skipButton);
    }
  }

  // --- network -----------------------------------------------------------------------------

  async send(method, path, body) {
    const controller = new AbortController();
    const timer = setTimeout(() => controller.abort(), REQUEST_TIMEOUT_MS);
    const headers = { Accept: "application/json" };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    try {
      return await fetch(this.api + path, {
        method,
        headers,
        body: body === undefined ? undefined : JSON.stringify(body),
        cache: "no-store",
        credentials: "same-origin",
        // A label still reaches the server when the tab is closed right after the key press.
        keepalive: method === "POST",
        signal: controller.signal,
      });
    } finally {
      clearTimeout(timer);
    }
  }

  /** The counter before the first query arrives (e.g. when none is ready). */
  async refreshCounter() {
    try {
      const response = await this.send("GET", "");
      if (response.ok && !this.counterSet) {
        const body = await response.json();
        if (!this.counterSet) this.setCounter(body.labels_given);
      }
    } catch {
      // the next answer brings the count anyway
    }
  }

  // --- view --------------------------------------------------------------------------------

  setCounter(value) {
    if (typeof value !== "number") return;
    this.counterSet = true;
    this.counter.textContent = String(value);
  }

  setQueryId(id) {
    this.stage.dataset.queryId = id;
    if (id) this.front.dataset.queryId = id;
  }

  /** The polite live status line. A transient text is replaced once a clip shows. */
  say(text, transient = false) {
    this.statusTransient = transient;
    if (this.status.textContent !== text) this.status.textContent = text;
  }

  /** A problem line; a sticky one stays until the participant's next action. */
  showProblem(text, sticky = false) {
    if (this.problemSticky && !sticky) return;
    this.problemSticky = sticky;
    this.problem.textContent = text;
    this.problem.hidden = false;
  }

  clearProblem(sticky = false) {
    if (this.problemSticky && !sticky) return;
    this.problemSticky = false;
    this.problem.hidden = true;
    this.problem.textContent = "";
  }

  render() {
    const canAnswer = !this.busy && this.phase === "ready" && this.query !== null;
    this.root.dataset.state = this.phase;
    this.stage.classList.toggle("is-busy", this.busy && this.phase !== "waiting");
    for (const button of [...this.rateButtons, this.skipButton]) {
      button.setAttribute("aria-disabled", String(!canAnswer));
    }
    this.undoButton.setAttribute("aria-disabled", String(this.fatal));
  }
}

const root = document.getElementById("rater");
if (root) new Rater(root).start();
