/* The labelling page's clip players and preloading.
 *
 * Each screen holds three stacked <video> players; one "set" is one player per screen (two
 * for a preference pair). The set on screen plays the current query, a second set loads the
 * upcoming query while it plays, and the third keeps the query before (an Undo brings it back
 * at once). Sets are reused least recently used first.
 */

import { RETRY_MIN_MS, backoff, sleep } from "./retry.js";

const CLIP_TIMEOUT_MS = 15000;
const CLIP_ATTEMPTS = 3;
const DRIFT_S = 0.1; // the two clips of a pair are re-aligned when further apart than this
const HAVE_FUTURE_DATA = 3;

/** What makes two queries the same on screen: the query and its clips. */
export const queryKey = (query) => `${query.query_id}|${query.clips.map((c) => c.url).join("|")}`;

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

/** One player per screen, loaded with one query's clip(s). */
export class ClipSet {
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

/** The stage's players, grouped in sets, and which set is on screen (`front`). */
export class Players {
  /** `onPlaying(video)`: a clip started to move; `onRefused()`: the browser would not autoplay. */
  constructor(stage, kind, { onPlaying, onRefused }) {
    this.kind = kind;
    this.onRefused = onRefused;
    // Three sets of players: set i is the i-th <video> of every screen.
    const screens = [...stage.querySelectorAll(".screen")];
    const perScreen = screens.map((screen) => [...screen.querySelectorAll("video.clip")]);
    this.sets = perScreen[0].map((_, i) => new ClipSet(perScreen.map((videos) => videos[i])));
    this.front = null; // the set on screen

    for (const set of this.sets) {
      for (const video of set.videos) {
        video.muted = true;
        video.addEventListener("playing", () => onPlaying(video));
        video.addEventListener("timeupdate", () => this.keepInSync(video));
        // A tap on a paused clip (autoplay refused, e.g. data saver) starts it (both of a pair).
        video.addEventListener("click", () => {
          if (this.front && this.front.videos.includes(video) && video.paused) this.play(this.front);
        });
      }
    }
  }

  /** A set holding `query` already, else the least recently used one not in `exclude`. */
  freeSet(query, exclude) {
    const holding = this.sets.find((s) => s.holds(query));
    if (holding) return holding;
    const candidates = this.sets.filter((s) => !exclude.includes(s));
    return candidates.sort((a, b) => a.usedAt - b.usedAt)[0];
  }

  /** Put `set` (holding query `queryId`) on screen, alone, and start it. */
  show(set, queryId) {
    for (const other of this.sets) {
      if (other !== set) this.hide(other);
    }
    this.front = set;
    set.usedAt = performance.now();
    const labels = this.kind === "preference" ? ["Left clip", "Right clip"] : ["Clip of the robot to rate"];
    set.videos.forEach((video, i) => {
      video.classList.add("is-active");
      video.removeAttribute("aria-hidden");
      video.setAttribute("aria-label", labels[i]);
      video.dataset.queryId = String(queryId);
    });
    this.play(set);
  }

  /** Nothing on screen. */
  clear() {
    if (this.front) this.hide(this.front);
    this.front = null;
  }

  hide(set) {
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
        if (!video.error && this.front === set) this.onRefused();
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
}
