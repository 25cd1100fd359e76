/* The labelling page's stage and timer: the countdown of a timed condition, kept by the
 * server's seconds-left (re-synced every 30 s), the stage as the server has it, and leaving the
 * stage (POST /advance) when practice is done or time is up.
 */

import { readError, retryable, send, sleep, untilAnswered } from "./retry.js";

const STAGE_SYNC_MS = 30000;
const ADVANCE_RETRY_MS = 400;
const ADVANCE_EARLY_TRIES = 8; // "still running" answers tolerated (clocks differ slightly)
const ADVANCE_ATTEMPTS = 6; // network errors and 5xx before the Continue / Start button comes back

/** "m:ss" (or "h:mm:ss") for a number of whole seconds. */
export function clock(seconds) {
  const s = Math.max(0, Math.floor(seconds));
  const h = Math.floor(s / 3600);
  const m = Math.floor((s % 3600) / 60);
  const rest = String(s % 60).padStart(2, "0");
  return h > 0 ? `${h}:${String(m).padStart(2, "0")}:${rest}` : `${m}:${rest}`;
}

/** GET the participant's stage; null if it could not be had. */
export async function fetchStage(api) {
  try {
    const response = await send(`${api}/stage`);
    return response.ok ? await response.json() : null;
  } catch {
    return null;
  }
}

/** The countdown of a timed condition, from the server's seconds-left (not the browser's clock). */
export class Countdown {
  /** `onTimeUp()` once it reaches zero, `onSync(stage)` with each re-synced stage (to see
   * whether it moved on elsewhere), `say(text)` for the one-minute warning. */
  constructor(root, api, { onTimeUp, onSync, say, paused }) {
    this.root = root;
    this.api = api;
    this.element = root.querySelector("#countdown");
    this.box = root.querySelector("#countdown-box");
    this.onTimeUp = onTimeUp;
    this.onSync = onSync;
    this.say = say;
    this.paused = paused; // true while nothing is to be synced (time up, stale, a fatal error)
    this.deadline = null; // performance.now() when time is up
    this.lastSecondShown = null;
    this.tickTimer = 0;
  }

  /** Start from the page's data-seconds-left, if the condition is timed. */
  start() {
    const secondsLeft = this.root.dataset.secondsLeft;
    if (secondsLeft === undefined || !this.element) return;
    this.set(Number(secondsLeft));
    setInterval(() => this.sync(), STAGE_SYNC_MS);
  }

  /** `seconds` left from `now` (a performance.now() reading). */
  set(seconds, now = performance.now()) {
    this.deadline = now + seconds * 1000;
    this.tick();
  }

  /** Time is up now: the clock shows zero. */
  stop() {
    this.deadline = performance.now();
    this.render();
  }

  tick() {
    if (this.deadline === null) return;
    clearTimeout(this.tickTimer);
    const left = (this.deadline - performance.now()) / 1000;
    this.render();
    if (left <= 0) {
      this.onTimeUp();
      return;
    }
    // Wake up just after the next whole second.
    this.tickTimer = setTimeout(() => this.tick(), Math.min(1000, (left % 1) * 1000 + 20));
  }

  render() {
    if (!this.element || this.deadline === null) return;
    const left = Math.max(0, Math.ceil((this.deadline - performance.now()) / 1000));
    if (left === this.lastSecondShown) return;
    this.lastSecondShown = left;
    this.element.textContent = clock(left);
    this.box?.classList.toggle("is-low", left <= 60);
    if (left === 60) this.say("One minute left.");
  }

  /** Re-sync with the server's clock. */
  async sync() {
    if (this.paused()) return;
    const sentAt = performance.now();
    const stage = await fetchStage(this.api);
    if (!stage || !this.onSync(stage)) return;
    if (typeof stage.seconds_left === "number" && !this.paused()) {
      this.set(stage.seconds_left, (sentAt + performance.now()) / 2);
    }
  }
}

/**
 * Leave stage `stageIndex` (POST /advance, safe to repeat). Resolves with "moved" (the page
 * should reload: the server shows what is next, also when the stage had already been left),
 * "running" (the server says the condition still runs after all) or "failed" (the network or
 * the server gave no answer in several tries; `onProblem(text, sticky)` said so).
 */
export async function leaveStage(api, stageIndex, { onProblem }) {
  for (let early = 0; ; ) {
    const response = await untilAnswered(() => send(`${api}/advance`, "POST", { from_stage: stageIndex }), {
      attempts: ADVANCE_ATTEMPTS,
      onRetry: (busy) => onProblem(busy ? "The server is busy — trying again…" : "Connection problem — trying again…"),
    });
    if (!response || retryable(response.status)) {
      onProblem(`Could not continue (${response ? `HTTP ${response.status}` : "no connection"}). Please try again.`, true);
      return "failed";
    }
    if (response.ok) return "moved";
    const error = await readError(response);
    if (error.code !== "condition_running") return "moved"; // e.g. already moved on
    if (++early >= ADVANCE_EARLY_TRIES) return "running";
    await sleep(ADVANCE_RETRY_MS); // the server's clock is a little behind ours
  }
}
