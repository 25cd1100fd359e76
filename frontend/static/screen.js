/**
 * What the labelling page says, apart from the clips: the live status line, the problem line,
 * the counter, practice labels left, the "done" panel (practice done, time up) and the brief
 * flash of the button just pressed. participant.js decides what to say;
 * this module owns the elements and how they change.
 */

const FLASH_MS = 180;

export class Screen {
  constructor(root) {
    this.root = root;
    this.counter = root.querySelector("#counter");
    // In practice the counter says "Practice 2 of 3": practice labels train nothing, so they are no "labels given".
    this.practiceTotal = root.dataset.stageKind === "practice" ? Number(root.dataset.practiceTotal || 0) : null;
    this.practiceCount = root.querySelector("#practice-left");
    this.status = root.querySelector("#status");
    this.problem = root.querySelector("#problem");
    this.done = root.querySelector("#done");
    this.doneTitle = root.querySelector("#done-title");
    this.doneText = root.querySelector("#done-text");
    this.doneButton = root.querySelector("#done-button");
    this.problemSticky = false;
    this.statusTransient = true; // a transient status is replaced once a clip shows
    this.counterSet = false;
    this.flashTimer = 0;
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

  /** Labels given, as the server counts them (not in practice: see setPracticeLeft). */
  setCounter(value) {
    if (typeof value !== "number" || this.practiceTotal !== null) return;
    this.counterSet = true;
    this.counter.textContent = String(value);
  }

  /** Practice labels left: the banner's "N left" and the counter's "Practice K of M", from one number. */
  setPracticeLeft(value) {
    if (this.practiceCount) this.practiceCount.textContent = String(value);
    if (this.practiceTotal !== null) {
      this.counter.textContent = `${Math.min(this.practiceTotal, Math.max(0, this.practiceTotal - value))} of ${this.practiceTotal}`;
    }
  }

  showDone(title, text, button) {
    this.doneTitle.textContent = title;
    this.doneText.textContent = text;
    this.doneButton.textContent = button;
    this.doneButton.setAttribute("aria-disabled", "false");
    this.done.hidden = false;
  }

  flash(button) {
    this.unflash();
    if (button) button.classList.add("is-chosen");
    clearTimeout(this.flashTimer);
    this.flashTimer = setTimeout(() => this.unflash(), FLASH_MS);
  }

  unflash() {
    for (const button of this.root.querySelectorAll(".is-chosen")) button.classList.remove("is-chosen");
  }
}
