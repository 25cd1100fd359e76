/* The participant's labelling page: rate one clip, or compare two, one label per key press or tap.
 *
 * Input: #rater's data-* attributes (API base URL, kind, stage index and kind, time left,
 * practice labels left) and the answer buttons' data-rating / data-preference / data-keys,
 * all written by participant.html. Everything else comes from the API.
 *
 * This module ties the page together; each part has its own module: the outbox and its retries
 * (outbox.js, on retry.js, which study.js shares), the clip players and preloading (clips.js),
 * the stage and its timer (stage.js), the keys (keys.js), the class anchors' overlay (anchors.js),
 * what the page says: status, problem line, counter, done panel (screen.js).
 *
 * Opening the page starts the participant (POST start): the GET of the page only reads, so a
 * link preview starts nothing.
 *
 * Preloading. `GET next` answers the query on screen and the `upcoming` one, which the server
 * has already served to this participant and makes current once the current one is answered.
 * The set of players on screen plays the current query, a second set loads the upcoming one.
 * On a label the upcoming set is swapped in at once, before anything is sent; the label is
 * then POSTed (through the outbox) and `next` fetched in the background, which names the new
 * upcoming query to preload. The server's answer is the truth: if its current query is not
 * the one on screen (an undo, a lost race, another tab), the page shows the server's.
 *
 * One action at a time: a query is answered at most once; while the next clip is not on
 * screen yet, keys are ignored (Undo excepted, which is queued).
 *
 * Stages: in practice, a banner counts the practice labels left and "Practice done" offers
 * Start; in a timed condition a countdown runs and "Time is up" offers Continue. Both POST
 * /advance and reload the page. The server's answers are told apart by their error `code`.
 */

import { startAnchors } from "./anchors.js";
import { Players, queryKey } from "./clips.js";
import { Keys, onTap } from "./keys.js";
import { Outbox, newLabelId } from "./outbox.js";
import { Screen } from "./screen.js";
import { RETRY_MIN_MS, backoff, readError, retryAfterMs, send, sleep, untilAnswered } from "./retry.js";
import { Countdown, fetchStage, leaveStage } from "./stage.js";

/** The server's estimated wait in words: its Wait-Estimate-S header, rounded to minutes. */
function waitWords(seconds) {
  const minutes = Math.round(seconds / 60);
  if (minutes < 1) return "less than a minute";
  return `about ${minutes} minute${minutes === 1 ? "" : "s"}`;
}

/**
 * What the waiting page says while no clip is ready, from the server's Wait-* headers, which one
 * function computes (app.participants.admission.wait_info): the clock stands still, their place
 * in line, and the estimated wait when the server sends one. Without one the page names no
 * figure: it never makes up its own. A run the researcher paused (Wait-Paused) has neither: the
 * page says the study is paused.
 */
function waitingText(response) {
  if (response.headers.get("Wait-Paused") === "1") {
    // A researcher paused their run: no place in line, no figure; it goes on when they resume it.
    return "The study is paused by the researcher. Your time stands still and nothing you gave is lost: "
      + "keep this page open, it goes on by itself when the study resumes.";
  }
  const place = response.headers.get("Wait-Place");
  const estimate = response.headers.get("Wait-Estimate-S");
  const workers = response.headers.get("Wait-Workers");
  if (place === null) return "Preparing the next clip… Your time stands still until it is ready.";
  let text = `Waiting for a trainer to make clips for you: you are number ${place} in line`;
  if (workers === "0") text += " (no trainer is running right now)";
  else if (estimate !== null) text += `, ${waitWords(Number(estimate))}`;
  return `${text}. Your time stands still meanwhile.`;
}

const DEFAULT_POLL_MS = 2000;
const UPCOMING_POLL_MS = 4000; // ask again for an upcoming query when the server had none
const MAX_RESPONSE_MS = 24 * 3600 * 1000; // the API's upper bound

class Labeller {
  constructor(root) {
    this.root = root;
    this.api = root.dataset.api;
    this.kind = root.dataset.kind === "preference" ? "preference" : "rating";
    this.stageIndex = Number(root.dataset.stage);
    this.practice = root.dataset.stageKind === "practice";
    this.practiceLeft = this.practice ? Number(root.dataset.practiceLeft || 0) : null;

    this.stage = root.querySelector("#stage");
    this.screen = new Screen(root);
    this.answerButtons = [...root.querySelectorAll("button.answer")];
    this.undoButton = root.querySelector("#undo");
    this.skipButton = root.querySelector("#skip");

    this.players = new Players(this.stage, this.kind, {
      onPlaying: (video) => this.onPlaying(video),
      onRefused: () => this.screen.say("Tap the clip to play it."),
    });
    this.outbox = new Outbox(this.api, this.stageIndex, {
      onRetry: (message) => this.screen.showProblem(message),
      onAnswer: () => this.screen.clearProblem(),
    });
    this.countdown = new Countdown(root, this.api, {
      onTimeUp: () => this.showTimeUp(),
      onSync: (stage) => this.stillHere(stage),
      say: (text) => this.screen.say(text),
      paused: () => this.phase === "time-up" || this.phase === "stale" || this.phase === "left" || this.fatal,
    });

    this.phase = "loading"; // loading | ready | waiting | practice-done | time-up | stale | left | error
    this.current = null; // {query, set, shown, shownAtIso, playStart}
    this.upcoming = null; // {query, set}
    this.version = 0; // bumped by every local action; a `next` answer older than it is stale
    this.syncing = false;
    this.syncAgain = false;
    this.pollTimer = 0;
    this.advancing = false;
    this.fatal = false;

    const keys = new Keys();
    const n = this.answerButtons.length;
    this.answerButtons.forEach((button, i) => {
      if (this.kind === "rating") {
        // 0 = worst .. 1 = best; style.css turns it into the button's colour.
        button.style.setProperty("--grade", n > 1 ? String(i / (n - 1)) : "0.5");
      }
      keys.bind(button);
      onTap(button, () => this.answer(button));
    });
    keys.bind(this.skipButton);
    onTap(this.skipButton, () => this.answer(this.skipButton));
    onTap(this.undoButton, () => this.requestUndo());
    this.screen.doneButton.addEventListener("click", () => this.onDoneButton());
    keys.listen({
      answer: (button) => this.answer(button),
      undo: () => this.requestUndo(),
      done: () => this.onDoneButton(),
      doneShown: () => !this.screen.done.hidden,
    });
    document.addEventListener("visibilitychange", () => {
      if (!document.hidden) this.kick(); // e.g. poll at once when coming back to a waiting page
    });
    window.addEventListener("online", () => this.kick());
  }

  async start() {
    this.outbox.load();
    this.countdown.start();
    this.refreshCounter();
    if (this.practice && this.practiceLeft <= 0) this.showPracticeDone();
    if (this.outbox.length) this.screen.say("Sending your last answers…", true);
    this.render();
    if (await this.startParticipant()) this.kick();
  }

  /** POST start (safe to repeat): the first visit starts the stage and queues the runs. */
  async startParticipant() {
    const response = await untilAnswered(() => send(`${this.api}/start`, "POST"), {
      onRetry: (busy) =>
        this.screen.showProblem(busy ? "The server is busy — trying again…" : "Connection problem — trying again…"),
    });
    if (response.ok) {
      this.screen.clearProblem();
      return true;
    }
    this.refused(await readError(response), "Cannot start");
    return false;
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
    this.screen.clearProblem(true);
    this.screen.flash(button);
    this.enqueue({ type: "label", body, name });
    const { query_id, kind, clips } = current.query;
    this.outbox.remember(body.id, { query_id, kind, clips });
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
    this.screen.clearProblem(true);
    this.screen.flash(this.undoButton);
    const last = this.outbox.takeLast();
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
    this.render();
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
          this.onSent(await this.outbox.sendFirst());
          sent = true;
          this.render();
        }
        if (this.fatal || this.phase === "time-up" || this.phase === "stale" || this.phase === "left") break;
        if (this.practice && sent) await this.refreshPractice();
        const version = this.version;
        const result = await this.fetchNext(version);
        if (result === null || version !== this.version || this.outbox.length) continue; // superseded
        this.handleNext(result);
        if (!this.syncAgain) break;
      }
    } catch (err) {
      console.error(err);
      this.screen.showProblem("Something went wrong. Please reload the page; your answers are kept.", true);
    } finally {
      this.syncing = false;
      this.render();
    }
  }

  /** What the server's answer to a label or an undo means for the page. */
  onSent({ item, answer, refused, offline }) {
    if (item.type === "label") {
      if (refused) {
        this.outbox.forget(item.body.id); // the practice count is re-read from the server after this
        this.refused(refused, "Your answer was not stored", true);
        return;
      }
      this.screen.setCounter(answer && answer.labels_given);
      if (item.body.skip) this.screen.say("Skipped.");
      else if (item.name) this.screen.say(`Saved “${item.name}”.`);
      return;
    }
    if (refused) {
      if (refused.code === "nothing_to_undo" || refused.code === "label_not_found") this.screen.say("There is nothing to undo.");
      else this.refused(refused, "Could not undo", true);
      return;
    }
    if (offline) {
      this.screen.showProblem("Could not undo because of a connection problem. Press Undo to try again.", true);
      return;
    }
    this.screen.setCounter(answer && answer.labels_given);
    if (this.practice && item.type === "undo-last") this.setPracticeLeft(this.practiceLeft + 1);
    const what = this.kind === "preference" ? "Compare these clips again." : "Rate this clip again.";
    this.screen.say(answer && answer.skipped ? "Skip undone. Here is that clip again." : `Undone. ${what}`);
  }

  /**
   * What a refusal by the server means, by its code: the stage's end, the study's, or a problem
   * to show (`what`: what did not work). With `mild`, a refusal that is none of these is told
   * and the page goes on; otherwise the page stops.
   */
  refused(error, what, mild = false) {
    switch (error.code) {
      case "time_up":
        this.showTimeUp();
        return;
      case "practice_finished":
        this.setPracticeLeft(0);
        this.showPracticeDone();
        return;
      case "study_closed":
        window.location.reload(); // the server shows the "study is closed" page
        return;
      case "left_study":
        this.leave(); // turned away (the study is full) or declined: the last page, with its code
        return;
      case "participant_not_found":
        this.fail(`This link does not work (${error.message}).`);
        return;
      default:
        if (mild) this.screen.showProblem(`${what}: ${error.message}.`, true);
        else this.fail(`${what}: ${error.message}.`);
    }
  }

  /** The server's `next` answer; null when a local action made the question stale. */
  async fetchNext(version) {
    for (let delay = RETRY_MIN_MS; ; delay = backoff(delay)) {
      const response = await untilAnswered(() => send(`${this.api}/next`), {
        stop: () => version !== this.version,
        onRetry: (busy) =>
          this.screen.showProblem(busy ? "The server is busy — trying again…" : "Connection problem — trying again…"),
      });
      if (response === null) return null;
      if (response.status === 204) {
        this.screen.clearProblem();
        return { status: 204, retryMs: retryAfterMs(response, DEFAULT_POLL_MS), wait: waitingText(response) };
      }
      if (!response.ok) return { status: response.status, error: await readError(response) };
      try {
        const body = await response.json();
        this.screen.clearProblem();
        return { status: 200, body };
      } catch {
        await sleep(delay); // a broken answer: ask again
      }
    }
  }

  handleNext(result) {
    if (this.phase === "time-up" || this.phase === "stale" || this.phase === "left" || this.fatal) return; // decided meanwhile
    if (result.status === 200) this.reconcile(result.body);
    else if (result.status === 204) this.showWaiting(result.retryMs, result.wait);
    else if (["time_up", "practice_finished", "study_closed", "left_study", "participant_not_found"].includes(result.error.code)) {
      this.refused(result.error, "Cannot load a clip");
    } else if (result.status === 409) this.showStale(); // no labelling here any more: the stage moved on
    else this.fail(`Cannot load a clip: ${result.error.message}.`);
  }

  /** Make the page show what the server says: its current query, and preload its upcoming one. */
  reconcile(next) {
    this.screen.setCounter(next.labels_given);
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
    const set = this.players.freeSet(query, [this.players.front, this.current && this.current.set]);
    this.upcoming = { query, set };
    set.load(query).then(() => this.render());
  }

  // --- showing clips -----------------------------------------------------------------------

  /** Make `query` the current one: on screen at once when its set is preloaded, else once loaded. */
  activate(query) {
    const set = this.players.freeSet(query, [this.players.front, this.upcoming && this.upcoming.set]);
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
      if (!ok) this.screen.showProblem("This clip could not be loaded. Press S to skip it.", true);
    });
  }

  /** Put `entry`'s set on screen and start it. */
  present(entry, preloaded) {
    entry.shown = true;
    this.players.show(entry.set, entry.query.query_id);
    this.stage.dataset.queryId = String(entry.query.query_id);
    this.stage.dataset.preloaded = String(preloaded);
    this.stage.classList.remove("is-empty");
    if (this.screen.statusTransient) {
      this.screen.say(this.kind === "preference" ? "Watch both clips, then choose." : "Rate this clip.");
    }
    this.screen.unflash();
    this.phase = "ready";
    this.render();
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
    if (text) this.screen.say(text, true);
    this.render();
  }

  showWaiting(pollMs, text = "Preparing the next clip…") {
    this.current = null;
    this.blank(); // the message is said once, in the status line below the clips, not over them
    this.screen.say(text, true);
    // The server's clock stands still while nothing is on offer: show its time left, not ours.
    if (this.countdown.deadline !== null) this.countdown.sync();
    this.phase = "waiting";
    this.schedulePoll(pollMs);
    this.render();
  }

  /** Nothing on screen: the stage shows its spinner; what is going on is the status line's to say. */
  blank() {
    this.players.clear();
    this.stage.dataset.queryId = "";
    this.stage.dataset.preloaded = "";
    this.stage.classList.add("is-empty");
    this.screen.unflash();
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
    this.screen.setPracticeLeft(this.practiceLeft);
  }

  /** Whether the server still has the participant in this page's stage; if not, say so. */
  stillHere(stage) {
    if (stage.left) {
      this.leave();
      return false;
    }
    if (stage.index === this.stageIndex) return true;
    this.showStale();
    return false;
  }

  /** Practice labels left, by the server (a refused label or undo makes the count differ). */
  async refreshPractice() {
    const stage = await fetchStage(this.api);
    if (stage && this.stillHere(stage) && typeof stage.practice_left === "number") {
      this.setPracticeLeft(stage.practice_left);
    }
  }

  showPracticeDone() {
    if (this.phase === "practice-done") return;
    this.current = null;
    this.blank();
    this.phase = "practice-done";
    this.screen.showDone(
      "Practice done",
      "Well done! Press Start when you are ready for the real round: from then on, your labels teach the robot.",
      "Start",
    );
    this.screen.say("Practice done. Press Start to begin.");
    this.render();
  }

  showTimeUp() {
    if (this.phase === "time-up") return;
    this.countdown.stop();
    this.current = null;
    this.upcoming = null;
    this.blank();
    this.phase = "time-up";
    this.clearPoll();
    this.screen.showDone("Time is up", "Thank you! This part is over. Press Continue to go on.", "Continue");
    this.screen.say("Time is up.");
    this.render();
  }

  /** The participant left the study (turned away, declined): the page reloads to its last page at once. */
  leave() {
    if (this.phase === "left") return;
    this.phase = "left";
    this.current = null;
    this.upcoming = null;
    this.clearPoll();
    this.blank();
    window.location.reload();
  }

  /** The study moved on elsewhere (another tab, the researcher): the page must be reloaded. */
  showStale() {
    if (this.phase === "stale") return;
    this.current = null;
    this.upcoming = null;
    this.blank();
    this.phase = "stale";
    this.clearPoll();
    this.screen.showDone("This part is over", "Press Continue to go on.", "Continue");
    this.render();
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
    const label = this.screen.doneButton.textContent;
    this.screen.doneButton.setAttribute("aria-disabled", "true");
    this.screen.doneButton.textContent = "Please wait…";
    this.screen.clearProblem(true);
    try {
      while (this.outbox.length || this.syncing) {
        if (!this.syncing) this.kick(); // what is pending goes first, or it would be refused
        await sleep(100);
      }
      if (this.phase !== "practice-done" && this.phase !== "time-up") return; // an undo came back
      const outcome = await leaveStage(this.api, this.stageIndex, {
        onProblem: (text, sticky) => this.screen.showProblem(text, sticky),
      });
      if (outcome === "moved") window.location.reload();
      else if (outcome === "running") await this.resumeIfRunning();
    } finally {
      this.advancing = false;
      if (!this.screen.done.hidden) {
        this.screen.doneButton.textContent = label;
        this.screen.doneButton.setAttribute("aria-disabled", "false");
      }
    }
  }

  /** The server says the condition still runs after all: back to labelling until it ends. */
  async resumeIfRunning() {
    const stage = await fetchStage(this.api);
    if (!stage || typeof stage.seconds_left !== "number" || stage.seconds_left <= 0) {
      this.screen.showProblem("The server has not ended this part yet. Please try again in a moment.", true);
      return;
    }
    this.screen.done.hidden = true;
    this.phase = "loading";
    this.countdown.set(stage.seconds_left);
    this.kick();
  }

  // --- view --------------------------------------------------------------------------------

  /** The counter before the first query arrives (e.g. when none is ready). */
  async refreshCounter() {
    try {
      const response = await send(this.api);
      if (response.ok && !this.screen.counterSet) {
        const body = await response.json();
        if (!this.screen.counterSet) this.screen.setCounter(body.labels_given);
      }
    } catch {
      // the next answer brings the count anyway
    }
  }

  fail(message) {
    this.fatal = true;
    this.phase = "error";
    this.current = null;
    this.upcoming = null;
    this.clearPoll();
    this.blank();
    this.screen.showProblem(message, true);
    this.screen.say("");
    this.render();
  }

  render() {
    const canAnswer = this.canAnswer();
    this.root.dataset.state = this.phase;
    this.root.dataset.pending = String(this.outbox.length);
    const upcoming = this.upcoming && this.upcoming.set.holds(this.upcoming.query) ? this.upcoming : null;
    this.stage.dataset.upcomingId = upcoming ? String(upcoming.query.query_id) : "";
    this.stage.dataset.upcomingReady = String(Boolean(upcoming && upcoming.set.playable));
    this.stage.classList.toggle("is-busy", this.phase === "loading" && this.players.front !== null);
    if (this.phase !== "practice-done" && this.phase !== "time-up" && this.phase !== "stale") this.screen.done.hidden = true;
    for (const button of [...this.answerButtons, this.skipButton]) {
      button.setAttribute("aria-disabled", String(!canAnswer));
    }
    const noUndo = this.fatal || this.phase === "time-up" || this.phase === "stale";
    this.undoButton.setAttribute("aria-disabled", String(noUndo));
  }
}

const root = document.getElementById("rater");
if (root) {
  startAnchors(); // first: while its overlay is open, it keeps the keys from the labeller
  new Labeller(root).start();
}
