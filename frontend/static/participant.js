/* The participant's labelling page: rate one clip, or compare two, one label per key press or tap.
 *
 * Input: #rater's data-* attributes (API base URL, kind, stage index and kind, time left,
 * practice labels left) and the answer buttons' data-rating / data-preference / data-keys,
 * all written by participant.html. Everything else comes from the API.
 *
 * Preloading. `GET next` answers the query on screen and the `upcoming` one, which the server
 * has already served to this participant and makes current once the current one is answered.
 * Each screen holds three stacked <video> players; one "set" is one player per screen (two
 * for a preference pair). The set on screen plays the current query, a second set loads the
 * upcoming query while it plays, and the third keeps the query before (an Undo brings it back
 * at once). On a label the upcoming set is swapped in at once, before anything is sent; the
 * label is then POSTed and `next` fetched in the background, which names the new upcoming
 * query to preload. The server's answer is the truth: if its current query is not the one on
 * screen (an undo, a lost race, another tab), the page shows the server's.
 *
 * Labels are never lost: each carries a client-made id and goes into an outbox kept in
 * localStorage until the server has it; it is re-sent with the same id after network errors
 * and 5xx (the server stores a replayed id once), also on the next visit, and with keepalive
 * so closing the tab does not cancel it. Undo is `DELETE labels/{id}`, safe to repeat, so it is
 * queued and retried the same way. The outbox is sent in order, one request at a time.
 *
 * One action at a time: a query is answered at most once; while the next clip is not on
 * screen yet, keys are ignored (Undo excepted, which is queued).
 *
 * Stages: in practice, a banner counts the practice labels left and "Practice done" offers
 * Start; in a timed condition a countdown runs from the server's seconds-left (re-synced
 * every 30 s) and "Time is up" offers Continue. Both POST /advance and reload the page.
 */

const RETRY_MIN_MS = 500;
const RETRY_MAX_MS = 10000;
const REQUEST_TIMEOUT_MS = 15000;
const CLIP_TIMEOUT_MS = 15000;
const CLIP_ATTEMPTS = 3;
const DEFAULT_POLL_MS = 2000;
const UPCOMING_POLL_MS = 4000; // ask again for an upcoming query when the server had none
const STAGE_SYNC_MS = 30000;
const ADVANCE_RETRY_MS = 400;
const ADVANCE_EARLY_TRIES = 8; // "still running" answers tolerated (clocks differ slightly)
const ADVANCE_ATTEMPTS = 6; // network errors and 5xx before the Continue / Start button comes back
const DRIFT_S = 0.1; // the two clips of a pair are re-aligned when further apart than this
const MAX_RESPONSE_MS = 24 * 3600 * 1000; // the API's upper bound
const HISTORY_SIZE = 50;

const HAVE_FUTURE_DATA = 3;

class HttpError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
  }
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
const backoff = (delay) => Math.min(delay * 2, RETRY_MAX_MS);
const retryable = (status) => status >= 500 || status === 429 || status === 408;
const isTimeUp = (detail) => /time is up/i.test(detail);
const isPracticeOver = (detail) => /practice round is finished/i.test(detail);
const isStillRunning = (detail) => /still running/i.test(detail);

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

/** "m:ss" (or "h:mm:ss") for a number of whole seconds. */
function clock(seconds) {
  const s = Math.max(0, Math.floor(seconds));
  const h = Math.floor(s / 3600);
  const m = Math.floor((s % 3600) / 60);
  const rest = String(s % 60).padStart(2, "0");
  return h > 0 ? `${h}:${String(m).padStart(2, "0")}:${rest}` : `${m}:${rest}`;
}

/** One value kept in localStorage as JSON; storage may be disabled or full. */
class Stored {
  constructor(key, fallback) {
    this.key = key;
    this.fallback = fallback;
  }
  load() {
    try {
      const raw = localStorage.getItem(this.key);
      return raw ? JSON.parse(raw) : this.fallback;
    } catch {
      return this.fallback;
    }
  }
  save(value) {
    try {
      localStorage.setItem(this.key, JSON.stringify(value));
    } catch {
      // the copy in memory still holds it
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

const queryKey = (query) => `${query.query_id}|${query.clips.map((c) => c.url).join("|")}`;

/** One player per screen, loaded with one query's clip(s). */
class ClipSet {
  constructor(videos) {
    this.videos = videos;
    this.query = null;
    this.key = "";
    this.ready = false;
    this.failed = false;
    this.promise = null;
    this.seq = 0;
    this.usedAt = 0; // for least-recently-used reuse
  }

  holds(query) {
    return this.query !== null && this.key === queryKey(query);
  }

  /** Load `query`'s clips until every player can play; resolves true when they can. */
  load(query) {
    if (this.holds(query) && this.promise && !this.failed) return this.promise;
    const seq = ++this.seq;
    this.query = query;
    this.key = queryKey(query);
    this.ready = false;
    this.failed = false;
    this.usedAt = performance.now();
    this.videos.forEach((video) => {
      video.dataset.queryId = String(query.query_id);
      delete video.dataset.preloaded;
    });
    this.promise = (async () => {
      for (let attempt = 1, delay = RETRY_MIN_MS; attempt <= CLIP_ATTEMPTS; attempt++, delay = backoff(delay)) {
        const ok = await Promise.all(this.videos.map((video, i) => loadVideo(video, query.clips[i].url, attempt > 1)));
        if (seq !== this.seq) return false;
        if (ok.every(Boolean)) {
          this.ready = true;
          this.videos.forEach((video) => {
            video.dataset.preloaded = "true";
          });
          return true;
        }
        if (attempt < CLIP_ATTEMPTS) await sleep(delay);
        if (seq !== this.seq) return false;
      }
      this.failed = true;
      return false;
    })();
    return this.promise;
  }

  /** Every player has data to play from (true of a preloaded set). */
  get playable() {
    return this.ready && this.videos.every((v) => v.readyState >= HAVE_FUTURE_DATA && !v.error);
  }
}

/** Load `url` into a paused player; true once it can play (readyState >= HAVE_FUTURE_DATA). */
function loadVideo(video, url, reload) {
  if (!reload && video.getAttribute("src") === url && video.readyState >= HAVE_FUTURE_DATA && !video.error) {
    return Promise.resolve(true);
  }
  return new Promise((resolve) => {
    const done = (ok) => {
      clearTimeout(timer);
      video.removeEventListener("canplay", onReady);
      video.removeEventListener("error", onError);
      resolve(ok);
    };
    const onReady = () => done(true);
    const onError = () => done(false);
    const timer = setTimeout(() => done(false), CLIP_TIMEOUT_MS);
    video.addEventListener("canplay", onReady);
    video.addEventListener("error", onError);
    video.pause();
    video.src = url;
    video.load();
  });
}

class Labeller {
  constructor(root) {
    this.root = root;
    this.api = root.dataset.api;
    this.kind = root.dataset.kind === "preference" ? "preference" : "rating";
    this.stageIndex = Number(root.dataset.stage);
    this.practice = root.dataset.stageKind === "practice";
    this.practiceLeft = this.practice ? Number(root.dataset.practiceLeft || 0) : null;

    this.stage = root.querySelector("#stage");
    this.overlayText = root.querySelector(".stage-overlay-text");
    this.counter = root.querySelector("#counter");
    this.countdown = root.querySelector("#countdown");
    this.practiceCount = root.querySelector("#practice-left");
    this.status = root.querySelector("#status");
    this.problem = root.querySelector("#problem");
    this.done = root.querySelector("#done");
    this.doneTitle = root.querySelector("#done-title");
    this.doneText = root.querySelector("#done-text");
    this.doneButton = root.querySelector("#done-button");
    this.answerButtons = [...root.querySelectorAll("button.answer")];
    this.undoButton = root.querySelector("#undo");
    this.skipButton = root.querySelector("#skip");

    // Three sets of players: set i is the i-th <video> of every screen.
    const screens = [...root.querySelectorAll("#stage .screen")];
    const perScreen = screens.map((screen) => [...screen.querySelectorAll("video.clip")]);
    this.sets = perScreen[0].map((_, i) => new ClipSet(perScreen.map((videos) => videos[i])));
    this.front = null; // the set on screen

    const suffix = `${this.api}:${this.stageIndex}`;
    this.outboxStore = new Stored(`rbrl:outbox:${suffix}`, []);
    this.historyStore = new Stored(`rbrl:labels:${suffix}`, []);
    this.outbox = []; // {type: "label", body, name} | {type: "undo", id} | {type: "undo-last"}
    this.history = []; // labels given and not undone, oldest first: {id, query}

    this.phase = "loading"; // loading | ready | waiting | practice-done | time-up | stale | error
    this.current = null; // {query, set, shown, shownAtIso, playStart}
    this.upcoming = null; // {query, set}
    this.version = 0; // bumped by every local action; a `next` answer older than it is stale
    this.syncing = false;
    this.syncAgain = false;
    this.pollTimer = 0;
    this.deadline = null; // performance.now() when time is up, for a timed condition
    this.lastSecondShown = null;
    this.advancing = false;
    this.problemSticky = false;
    this.statusTransient = true;
    this.counterSet = false;
    this.fatal = false;

    this.keys = new Map(); // key -> button
    const n = this.answerButtons.length;
    this.answerButtons.forEach((button, i) => {
      if (this.kind === "rating") {
        // 0 = worst .. 1 = best; style.css turns it into the button's colour.
        button.style.setProperty("--grade", n > 1 ? String(i / (n - 1)) : "0.5");
      }
      this.bindKeys(button);
      button.addEventListener("click", (event) => this.onButton(event, () => this.answer(button)));
    });
    this.bindKeys(this.skipButton);
    this.skipButton.addEventListener("click", (event) => this.onButton(event, () => this.answer(this.skipButton)));
    this.undoButton.addEventListener("click", (event) => this.onButton(event, () => this.requestUndo()));
    this.doneButton.addEventListener("click", () => this.onDoneButton());
    document.addEventListener("keydown", (event) => this.onKey(event));
    document.addEventListener("visibilitychange", () => {
      if (!document.hidden) this.kick(); // e.g. poll at once when coming back to a waiting page
    });
    window.addEventListener("online", () => this.kick());

    for (const set of this.sets) {
      for (const video of set.videos) {
        video.muted = true;
        video.addEventListener("playing", () => this.onPlaying(video));
        video.addEventListener("timeupdate", () => this.keepInSync(video));
        // A tap on a paused clip (autoplay refused, e.g. data saver) starts it (both of a pair).
        video.addEventListener("click", () => {
          if (this.front && this.front.videos.includes(video) && video.paused) this.play(this.front);
        });
      }
    }
  }

  bindKeys(button) {
    for (const key of (button.dataset.keys || "").split(/\s+/)) {
      if (key) this.keys.set(key === "Space" ? " " : key, button);
    }
  }

  start() {
    this.outbox = this.outboxStore.load().filter((item) => item && (item.type === "label" || item.type === "undo"));
    this.history = this.historyStore.load().filter((item) => item && item.id && item.query);
    this.adoptOldOutbox();
    this.forgetOtherStages();
    this.startCountdown();
    this.refreshCounter();
    if (this.practice && this.practiceLeft <= 0) this.showPracticeDone();
    if (this.outbox.length) this.say("Sending your last answers…", true);
    this.render();
    this.kick();
  }

  /** A label left by the page's earlier version, which kept one under another key. */
  adoptOldOutbox() {
    const old = new Stored(`rbrl:pending-label:${this.api}`, null);
    const body = old.load();
    if (body && body.id && body.query_id !== undefined && !this.outbox.some((i) => i.body && i.body.id === body.id)) {
      this.outbox.unshift({ type: "label", body, name: null });
      this.saveOutbox();
    }
    old.clear();
  }

  /** Outboxes and histories of this participant's other stages can never be sent or undone now. */
  forgetOtherStages() {
    try {
      const mine = new Set([this.outboxStore.key, this.historyStore.key]);
      const prefixes = [`rbrl:outbox:${this.api}:`, `rbrl:labels:${this.api}:`];
      for (let i = localStorage.length - 1; i >= 0; i--) {
        const key = localStorage.key(i);
        if (key && !mine.has(key) && prefixes.some((p) => key.startsWith(p))) localStorage.removeItem(key);
      }
    } catch {
      // storage disabled
    }
  }

  // --- answers -----------------------------------------------------------------------------

  canAnswer() {
    return this.phase === "ready" && this.current !== null && this.current.shown && !this.fatal;
  }

  /** The label body a button gives for the current query. */
  value(button) {
    if (button === this.skipButton) return { skip: true };
    if (button.dataset.rating !== undefined) return { rating: Number(button.dataset.rating) };
    const p = button.dataset.preference;
    return { preference: p === "cant-tell" ? null : Number(p) }; // null is sent: "can't tell"
  }

  /** Answer the current query with `button`'s value, show the upcoming one at once. */
  answer(button) {
    if (!this.canAnswer()) return; // never twice for one query, nothing while the next is loading
    const pressedAt = performance.now();
    const current = this.current;
    const body = { id: newLabelId(), query_id: current.query.query_id, ...this.value(button) };
    if (current.playStart !== null) {
      const ms = Math.round((pressedAt - current.playStart) * 10) / 10;
      body.client_shown_at = current.shownAtIso;
      if (ms >= 0 && ms <= MAX_RESPONSE_MS) body.response_ms = ms;
    }
    const name = button === this.skipButton ? null : button.querySelector(".answer-label")?.textContent.trim() || null;
    this.clearProblem(true);
    this.flash(button);
    this.enqueue({ type: "label", body, name });
    const { query_id, kind, clips } = current.query;
    this.history.push({ id: body.id, query: { query_id, kind, clips } });
    if (this.history.length > HISTORY_SIZE) this.history.splice(0, this.history.length - HISTORY_SIZE);
    this.historyStore.save(this.history);
    this.current = null;

    if (this.practice) {
      this.setPracticeLeft(this.practiceLeft - 1);
      if (this.practiceLeft <= 0) {
        this.showPracticeDone();
        this.kick();
        return;
      }
    }
    const upcoming = this.upcoming;
    this.upcoming = null;
    if (upcoming) this.activate(upcoming.query); // instant when it is preloaded
    else this.showLoading();
    this.kick();
  }

  requestUndo() {
    if (this.fatal || this.phase === "time-up" || this.phase === "stale") return;
    this.clearProblem(true);
    this.flash(this.undoButton);
    const last = this.history.pop();
    this.historyStore.save(this.history);
    if (!last) {
      // Nothing given on this page (e.g. storage was cleared): undo whatever the server has last.
      this.enqueue({ type: "undo-last" });
      this.current = null;
      this.upcoming = null;
      this.showLoading("Undoing…");
      this.kick();
      return;
    }
    this.enqueue({ type: "undo", id: last.id });
    if (this.practice) this.setPracticeLeft(this.practiceLeft + 1);
    // As the server will have it: the undone query in front, the one on screen after it.
    const previous = this.current;
    this.upcoming = previous ? { query: previous.query, set: previous.set } : null;
    this.current = null;
    this.activate(last.query);
    this.kick();
  }

  enqueue(item) {
    this.version++;
    this.outbox.push(item);
    this.saveOutbox();
    this.render();
  }

  saveOutbox() {
    // "undo-last" is not safe to repeat after a reload: it stays in memory only.
    const lasting = this.outbox.filter((item) => item.type !== "undo-last");
    if (lasting.length) this.outboxStore.save(lasting);
    else this.outboxStore.clear();
  }

  // --- background sync ---------------------------------------------------------------------

  /** Send the outbox in order, then ask the server what to show; one loop at a time. */
  async kick() {
    if (this.syncing) {
      this.syncAgain = true;
      return;
    }
    this.syncing = true;
    this.clearPoll();
    try {
      for (;;) {
        this.syncAgain = false;
        let sent = false;
        while (this.outbox.length && !this.fatal) {
          await this.sendFirst();
          sent = true;
          this.render();
        }
        if (this.fatal || this.phase === "time-up" || this.phase === "stale") break;
        if (this.practice && sent) await this.refreshPractice();
        const version = this.version;
        const result = await this.fetchNext(version);
        if (result === null || version !== this.version || this.outbox.length) continue; // superseded
        this.handleNext(result);
        if (!this.syncAgain) break;
      }
    } catch (err) {
      console.error(err);
      this.showProblem("Something went wrong. Please reload the page; your answers are kept.", true);
    } finally {
      this.syncing = false;
      this.render();
    }
  }

  /** Send the first outbox item until the server has answered it; then drop it. */
  async sendFirst() {
    const item = this.outbox[0];
    // Dropped only once answered: if anything else goes wrong it stays, also in storage.
    if (item.type === "label") await this.sendLabel(item);
    else await this.sendUndo(item);
    if (this.outbox[0] === item) this.outbox.shift();
    this.saveOutbox();
  }

  async sendLabel(item) {
    let label;
    try {
      label = await this.request("POST", "/labels", item.body, {
        network: "Connection problem — your answer is kept and will be sent again…",
        busy: "The server is busy — your answer is kept and will be sent again…",
      });
    } catch (err) {
      if (!(err instanceof HttpError)) throw err;
      this.forget(item.body.id); // the practice count is re-read from the server after this
      if (isTimeUp(err.message)) this.showTimeUp();
      else if (isPracticeOver(err.message)) this.showPracticeDone();
      else this.showProblem(`Your answer was not stored: ${err.message}.`, true);
      return;
    }
    this.setCounter(label && label.labels_given);
    if (item.body.skip) this.say("Skipped.");
    else if (item.name) this.say(`Saved “${item.name}”.`);
  }

  async sendUndo(item) {
    const path = item.type === "undo" ? `/labels/${encodeURIComponent(item.id)}` : "/labels/last";
    let label;
    try {
      // DELETE labels/{id} is safe to repeat; DELETE labels/last is not, so it is sent once.
      label = await this.request("DELETE", path, undefined, {
        network: "Connection problem — your undo will be sent again…",
        busy: "The server is busy — your undo will be sent again…",
        once: item.type !== "undo",
      });
    } catch (err) {
      if (err instanceof HttpError) {
        if (isTimeUp(err.message)) this.showTimeUp();
        else if (err.status === 404) this.say("There is nothing to undo.");
        else this.showProblem(`Could not undo: ${err.message}.`, true);
        return;
      }
      if (item.type === "undo") throw err;
      this.showProblem("Could not undo because of a connection problem. Press Undo to try again.", true);
      return;
    }
    this.setCounter(label && label.labels_given);
    if (this.practice && item.type === "undo-last") this.setPracticeLeft(this.practiceLeft + 1);
    const what = this.kind === "preference" ? "Compare these clips again." : "Rate this clip again.";
    this.say(label && label.skipped ? "Skip undone. Here is that clip again." : `Undone. ${what}`);
  }

  /**
   * One request until the server answers it: network errors and 5xx are retried with the same
   * body (unless `once`); a 2xx resolves with its JSON body, any other status throws HttpError.
   */
  async request(method, path, body, messages = {}) {
    for (let delay = RETRY_MIN_MS; ; delay = backoff(delay)) {
      let response;
      try {
        response = await this.send(method, path, body);
      } catch (err) {
        if (messages.once) throw err;
        this.showProblem(messages.network || "Connection problem — trying again…");
        await sleep(delay);
        continue;
      }
      if (response.ok) {
        this.clearProblem();
        return response.json().catch(() => null);
      }
      if (retryable(response.status) && !(messages.once && response.status >= 500)) {
        this.showProblem(messages.busy || "The server is busy — trying again…");
        await sleep(retryAfterMs(response, delay));
        continue;
      }
      throw new HttpError(response.status, await errorDetail(response));
    }
  }

  /** The server's `next` answer; null when a local action made the question stale. */
  async fetchNext(version) {
    for (let delay = RETRY_MIN_MS; ; delay = backoff(delay)) {
      if (version !== this.version) return null;
      let response;
      try {
        response = await this.send("GET", "/next");
      } catch {
        if (version !== this.version) return null;
        this.showProblem("Connection problem — trying again…");
        await sleep(delay);
        continue;
      }
      if (response.status === 204) {
        this.clearProblem();
        return { status: 204, retryMs: retryAfterMs(response, DEFAULT_POLL_MS) };
      }
      if (response.ok) {
        try {
          const body = await response.json();
          this.clearProblem();
          return { status: 200, body };
        } catch {
          await sleep(delay);
          continue;
        }
      }
      if (retryable(response.status)) {
        this.showProblem("The server is busy — trying again…");
        await sleep(retryAfterMs(response, delay));
        continue;
      }
      return { status: response.status, detail: await errorDetail(response) };
    }
  }

  handleNext(result) {
    if (this.phase === "time-up" || this.phase === "stale" || this.fatal) return; // decided meanwhile
    if (result.status === 200) {
      this.reconcile(result.body);
    } else if (result.status === 204) {
      this.showWaiting(result.retryMs);
    } else if (result.status === 409 && isTimeUp(result.detail)) {
      this.showTimeUp();
    } else if (result.status === 409 && isPracticeOver(result.detail)) {
      this.setPracticeLeft(0);
      this.showPracticeDone();
    } else if (result.status === 409) {
      this.showStale();
    } else if (result.status === 404) {
      this.fail(`This link does not work (${result.detail}).`);
    } else {
      this.fail(`Cannot load a clip: ${result.detail}.`);
    }
  }

  /** Make the page show what the server says: its current query, and preload its upcoming one. */
  reconcile(next) {
    this.setCounter(next.labels_given);
    if (!this.valid(next) || (next.upcoming && !this.valid(next.upcoming))) {
      this.fail(
        this.kind === "preference"
          ? "This page shows pairs of clips, and this study asks something else. Please reload the page."
          : "This page shows clips to rate, and this study asks something else. Please reload the page.",
      );
      return;
    }
    if (typeof next.practice === "boolean" && next.practice !== this.practice) {
      this.showStale(); // the stage moved on elsewhere
      return;
    }
    const current = this.current;
    if (!current || queryKey(current.query) !== queryKey(next)) {
      this.activate(next);
    } else if (current.shown) {
      this.phase = "ready";
    }
    const up = next.upcoming;
    if (!up) {
      this.upcoming = null;
      if (this.phase === "ready") this.schedulePoll(UPCOMING_POLL_MS);
    } else if (!this.upcoming || queryKey(this.upcoming.query) !== queryKey(up)) {
      this.preload(up);
    }
    this.render();
  }

  valid(query) {
    const clips = this.kind === "preference" ? 2 : 1;
    return query.kind === this.kind && Array.isArray(query.clips) && query.clips.length === clips;
  }

  preload(query) {
    const set = this.freeSet(query, [this.front, this.current && this.current.set]);
    this.upcoming = { query, set };
    set.load(query).then(() => this.render());
  }

  /** A set holding `query` already, else the least recently used one not in `exclude`. */
  freeSet(query, exclude) {
    const holding = this.sets.find((s) => s.holds(query));
    if (holding) return holding;
    const candidates = this.sets.filter((s) => !exclude.includes(s));
    return candidates.sort((a, b) => a.usedAt - b.usedAt)[0];
  }

  // --- showing clips -----------------------------------------------------------------------

  /** Make `query` the current one: on screen at once when its set is preloaded, else once loaded. */
  activate(query) {
    const set = this.freeSet(query, [this.front, this.upcoming && this.upcoming.set]);
    if (this.upcoming && this.upcoming.set === set) this.upcoming = null; // it becomes current
    const entry = { query, set, shown: false, shownAtIso: null, playStart: null };
    this.current = entry;
    if (set.holds(query) && set.playable) {
      this.present(entry, true);
      return;
    }
    this.showLoading();
    set.load(query).then((ok) => {
      if (this.current !== entry || entry.shown) return;
      if (this.phase !== "loading" && this.phase !== "waiting") return; // e.g. time is up meanwhile
      this.present(entry, false);
      if (!ok) this.showProblem("This clip could not be loaded. Press S to skip it.", true);
    });
  }

  /** Put `entry`'s set on screen and start it. */
  present(entry, preloaded) {
    const set = entry.set;
    for (const other of this.sets) {
      if (other !== set) this.hideSet(other);
    }
    this.front = set;
    set.usedAt = performance.now();
    const labels = this.kind === "preference" ? ["Left clip", "Right clip"] : ["Clip of the robot to rate"];
    set.videos.forEach((video, i) => {
      video.classList.add("is-active");
      video.removeAttribute("aria-hidden");
      video.setAttribute("aria-label", labels[i]);
      video.dataset.queryId = String(entry.query.query_id);
    });
    entry.shown = true;
    this.stage.dataset.queryId = String(entry.query.query_id);
    this.stage.dataset.preloaded = String(preloaded);
    this.stage.classList.remove("is-empty");
    this.overlayText.textContent = "";
    this.play(set);
    if (this.statusTransient) {
      this.say(this.kind === "preference" ? "Watch both clips, then choose." : "Rate this clip.");
    }
    this.unflash();
    this.phase = "ready";
    this.render();
  }

  hideSet(set) {
    for (const video of set.videos) {
      video.pause();
      video.classList.remove("is-active");
      video.setAttribute("aria-hidden", "true");
      video.removeAttribute("aria-label");
    }
  }

  /** Start a set's players together from the beginning. */
  play(set) {
    for (const video of set.videos) {
      if (video.currentTime !== 0) video.currentTime = 0;
    }
    for (const video of set.videos) {
      video.play().catch(() => {
        if (!video.error && this.front === set) this.say("Tap the clip to play it.");
      });
    }
  }

  /** The right clip of a pair follows the left one. */
  keepInSync(video) {
    const set = this.front;
    if (!set || set.videos.length < 2 || video !== set.videos[0]) return;
    const [lead, follower] = set.videos;
    if (lead.paused || lead.seeking || follower.seeking) return;
    if (follower.paused && !lead.paused) follower.play().catch(() => {});
    const drift = Math.abs(follower.currentTime - lead.currentTime);
    const duration = Math.min(lead.duration, follower.duration);
    // Just after one of them looped the two read far apart for a moment; that is no drift.
    if (drift > DRIFT_S && (!Number.isFinite(duration) || drift < duration - DRIFT_S)) {
      follower.currentTime = Math.min(lead.currentTime, follower.duration || lead.currentTime);
    }
  }

  /** The moment a clip starts playing is when the participant first sees it move. */
  onPlaying(video) {
    const current = this.current;
    if (!current || !current.shown || !current.set.videos.includes(video) || current.playStart !== null) return;
    current.playStart = performance.now();
    current.shownAtIso = new Date().toISOString();
  }

  /** The answered clip stays on screen, dimmed, until the next one can play. */
  showLoading(text) {
    this.phase = "loading";
    if (text) this.say(text, true);
    this.render();
  }

  showWaiting(pollMs) {
    this.current = null;
    this.blank("Preparing the next clip…");
    this.say("Preparing the next clip…", true);
    this.phase = "waiting";
    this.schedulePoll(pollMs);
    this.render();
  }

  /** Nothing on screen: the overlay shows `text`. */
  blank(text) {
    if (this.front) this.hideSet(this.front);
    this.front = null;
    this.stage.dataset.queryId = "";
    this.stage.dataset.preloaded = "";
    this.stage.classList.add("is-empty");
    this.overlayText.textContent = text;
    this.unflash();
  }

  schedulePoll(ms) {
    this.clearPoll();
    this.pollTimer = setTimeout(() => {
      this.pollTimer = 0;
      this.kick();
    }, ms);
  }

  clearPoll() {
    if (this.pollTimer) clearTimeout(this.pollTimer);
    this.pollTimer = 0;
  }

  // --- stages: practice done, time is up ---------------------------------------------------

  setPracticeLeft(value) {
    if (!this.practice) return;
    this.practiceLeft = Math.max(0, value);
    if (this.practiceCount) this.practiceCount.textContent = String(this.practiceLeft);
  }

  /** Practice labels left, by the server (a refused label or undo makes the count differ). */
  async refreshPractice() {
    const stage = await this.fetchStage();
    if (!stage) return;
    if (stage.index !== this.stageIndex) {
      this.showStale();
      return;
    }
    if (typeof stage.practice_left === "number") this.setPracticeLeft(stage.practice_left);
  }

  showPracticeDone() {
    if (this.phase === "practice-done") return;
    this.current = null;
    this.blank("");
    this.phase = "practice-done";
    this.showDone(
      "Practice done",
      "Well done! Press Start when you are ready for the real round: from then on, your labels teach the robot.",
      "Start",
    );
    this.say("Practice done. Press Start to begin.");
    this.render();
  }

  showTimeUp() {
    if (this.phase === "time-up") return;
    this.deadline = performance.now();
    this.renderCountdown();
    this.current = null;
    this.upcoming = null;
    this.blank("");
    this.phase = "time-up";
    this.clearPoll();
    this.showDone("Time is up", "Thank you! This part is over. Press Continue to go on.", "Continue");
    this.say("Time is up.");
    this.render();
  }

  /** The study moved on elsewhere (another tab, the researcher): the page must be reloaded. */
  showStale() {
    if (this.phase === "stale") return;
    this.current = null;
    this.upcoming = null;
    this.blank("");
    this.phase = "stale";
    this.clearPoll();
    this.showDone("This part is over", "Press Continue to go on.", "Continue");
    this.render();
  }

  showDone(title, text, button) {
    this.doneTitle.textContent = title;
    this.doneText.textContent = text;
    this.doneButton.textContent = button;
    this.doneButton.setAttribute("aria-disabled", "false");
    this.done.hidden = false;
  }

  onDoneButton() {
    if (this.advancing) return;
    if (this.phase === "stale") {
      window.location.reload();
      return;
    }
    if (this.phase === "practice-done" || this.phase === "time-up") this.advance();
  }

  /** Leave this stage: send what is pending, POST advance, reload (the server shows what is next). */
  async advance() {
    this.advancing = true;
    const label = this.doneButton.textContent;
    this.doneButton.setAttribute("aria-disabled", "true");
    this.doneButton.textContent = "Please wait…";
    this.clearProblem(true);
    try {
      while (this.outbox.length || this.syncing) {
        if (!this.syncing) this.kick(); // what is pending goes first, or it would be refused
        await sleep(100);
      }
      if (this.phase !== "practice-done" && this.phase !== "time-up") return; // an undo came back
      for (let early = 0, failures = 0, delay = RETRY_MIN_MS; ; ) {
        let response;
        try {
          response = await this.send("POST", "/advance", { from_stage: this.stageIndex });
        } catch {
          response = null;
        }
        if (response && response.ok) {
          window.location.reload();
          return;
        }
        if (!response || retryable(response.status)) {
          // Safe to repeat (the server ignores a second advance from the same stage), but not
          // for ever: after a few tries the participant gets the button back.
          if (++failures >= ADVANCE_ATTEMPTS) {
            this.showProblem(`Could not continue (${response ? `HTTP ${response.status}` : "no connection"}). Please try again.`, true);
            return;
          }
          this.showProblem(response ? "The server is busy — trying again…" : "Connection problem — trying again…");
          await sleep(response ? retryAfterMs(response, delay) : delay);
          delay = backoff(delay);
          continue;
        }
        const detail = await errorDetail(response);
        if (response.status === 409 && isStillRunning(detail) && ++early < ADVANCE_EARLY_TRIES) {
          await sleep(ADVANCE_RETRY_MS); // the server's clock is a little behind ours
          continue;
        }
        if (response.status === 409 && isStillRunning(detail)) {
          await this.resumeIfRunning();
          return;
        }
        window.location.reload(); // e.g. already moved on: the server shows where they are
        return;
      }
    } finally {
      this.advancing = false;
      if (!this.done.hidden) {
        this.doneButton.textContent = label;
        this.doneButton.setAttribute("aria-disabled", "false");
      }
    }
  }

  /** The server says the condition still runs after all: back to labelling until it ends. */
  async resumeIfRunning() {
    const stage = await this.fetchStage();
    if (!stage || typeof stage.seconds_left !== "number" || stage.seconds_left <= 0) {
      this.showProblem("The server has not ended this part yet. Please try again in a moment.", true);
      return;
    }
    this.deadline = performance.now() + stage.seconds_left * 1000;
    this.done.hidden = true;
    this.phase = "loading";
    this.tick();
    this.kick();
  }

  // --- countdown -----------------------------------------------------------------------------

  startCountdown() {
    const secondsLeft = this.root.dataset.secondsLeft;
    if (secondsLeft === undefined || !this.countdown) return;
    this.deadline = performance.now() + Number(secondsLeft) * 1000;
    this.tick();
    setInterval(() => this.syncClock(), STAGE_SYNC_MS);
  }

  tick() {
    if (this.deadline === null) return;
    clearTimeout(this.tickTimer);
    const left = (this.deadline - performance.now()) / 1000;
    this.renderCountdown();
    if (left <= 0) {
      this.showTimeUp();
      return;
    }
    // Wake up just after the next whole second.
    this.tickTimer = setTimeout(() => this.tick(), Math.min(1000, (left % 1) * 1000 + 20));
  }

  renderCountdown() {
    if (!this.countdown || this.deadline === null) return;
    const left = Math.max(0, Math.ceil((this.deadline - performance.now()) / 1000));
    if (left === this.lastSecondShown) return;
    this.lastSecondShown = left;
    this.countdown.textContent = clock(left);
    this.root.querySelector("#countdown-box")?.classList.toggle("is-low", left <= 60);
    if (left === 60) this.say("One minute left.");
  }

  /** Re-sync the countdown with the server's clock. */
  async syncClock() {
    if (this.phase === "time-up" || this.phase === "stale" || this.fatal) return;
    const sentAt = performance.now();
    const stage = await this.fetchStage();
    if (!stage) return;
    if (stage.index !== this.stageIndex) {
      this.showStale();
      return;
    }
    if (typeof stage.seconds_left === "number" && this.phase !== "time-up") {
      const midway = (sentAt + performance.now()) / 2;
      this.deadline = midway + stage.seconds_left * 1000;
      this.tick();
    }
  }

  async fetchStage() {
    try {
      const response = await this.send("GET", "/stage");
      return response.ok ? await response.json() : null;
    } catch {
      return null;
    }
  }

  // --- input -------------------------------------------------------------------------------

  /** A click or tap. A pointer click leaves no focus behind, so a later Space is not a click. */
  onButton(event, action) {
    if (event.detail > 0 && event.currentTarget instanceof HTMLElement) event.currentTarget.blur();
    action();
  }

  onKey(event) {
    if (event.defaultPrevented || event.altKey || event.ctrlKey || event.metaKey || event.isComposing) return;
    const target = event.target;
    if (target instanceof HTMLElement && (target.isContentEditable || /^(INPUT|TEXTAREA|SELECT)$/.test(target.tagName))) {
      return;
    }
    // A focused button keeps its own Space and Enter (keyboard users activate it that way).
    if (target instanceof HTMLButtonElement && (event.key === " " || event.key === "Enter")) return;
    if (event.key === "Backspace") {
      event.preventDefault();
      if (!event.repeat) this.requestUndo();
      return;
    }
    if (event.key === "Enter" && !this.done.hidden) {
      event.preventDefault();
      if (!event.repeat) this.onDoneButton(); // Start / Continue
      return;
    }
    const button = this.keys.get(event.key);
    if (!button) return;
    event.preventDefault();
    if (!event.repeat) this.answer(button);
  }

  flash(button) {
    this.unflash();
    if (button) button.classList.add("is-chosen");
    clearTimeout(this.flashTimer);
    this.flashTimer = setTimeout(() => this.unflash(), 180);
  }

  unflash() {
    for (const button of this.root.querySelectorAll(".is-chosen")) button.classList.remove("is-chosen");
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
        // A label (or undo) still reaches the server when the tab is closed right after it.
        keepalive: method === "POST" || method === "DELETE",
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

  fail(message) {
    this.fatal = true;
    this.phase = "error";
    this.current = null;
    this.upcoming = null;
    this.clearPoll();
    this.blank("");
    this.showProblem(message, true);
    this.say("");
    this.render();
  }

  /** Forget a label the server refused: it cannot be undone. */
  forget(id) {
    const i = this.history.findIndex((h) => h.id === id);
    if (i >= 0) {
      this.history.splice(i, 1);
      this.historyStore.save(this.history);
    }
  }

  setCounter(value) {
    if (typeof value !== "number") return;
    this.counterSet = true;
    this.counter.textContent = String(value);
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
    const canAnswer = this.canAnswer();
    this.root.dataset.state = this.phase;
    this.root.dataset.pending = String(this.outbox.length);
    const upcoming = this.upcoming && this.upcoming.set.holds(this.upcoming.query) ? this.upcoming : null;
    this.stage.dataset.upcomingId = upcoming ? String(upcoming.query.query_id) : "";
    this.stage.dataset.upcomingReady = String(Boolean(upcoming && upcoming.set.playable));
    this.stage.classList.toggle("is-busy", this.phase === "loading" && this.front !== null);
    if (this.phase !== "practice-done" && this.phase !== "time-up" && this.phase !== "stale") this.done.hidden = true;
    for (const button of [...this.answerButtons, this.skipButton]) {
      button.setAttribute("aria-disabled", String(!canAnswer));
    }
    const noUndo = this.fatal || this.phase === "time-up" || this.phase === "stale";
    this.undoButton.setAttribute("aria-disabled", String(noUndo));
  }
}

const root = document.getElementById("rater");
if (root) new Labeller(root).start();
