/**
 * What the labelling page says, apart from the clips: the live status line, the problem line,
 * the counter, practice labels left, the stage overlay, the "done" panel (practice done, time
 * up) and the brief flash of the button just pressed. participant.js decides what to say;
 * this module owns the elements and how they change.
 */

const FLASH_MS = 180;

export class Screen {
  constructor(root) {
    this.root = root;
    this.overlayText = root.querySelector(".stage-overlay-text");
    this.counter = root.querySelector("#counter");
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

  /** Labels given, as the server counts them. */
  setCounter(value) {
    if (typeof value !== "number") return;
    this.counterSet = true;
    this.counter.textContent = String(value);
  }

  setPracticeLeft(value) {
    if (this.practiceCount) this.practiceCount.textContent = String(value);
  }

  /** The text over an empty stage. */
  overlay(text) {
    this.overlayText.textContent = text;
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
