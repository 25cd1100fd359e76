/* The labelling page's keys: each answer button names its keys (data-keys, written by
 * participant.html); Backspace undoes, Enter presses Start / Continue. One action per key press
 * (a held key repeats nothing), and keys typed into a form control or on a focused button are
 * theirs.
 */

export class Keys {
  constructor() {
    this.buttons = new Map(); // key -> button
  }

  /** The button's data-keys ("Space" is the space bar) press it. */
  bind(button) {
    for (const key of (button.dataset.keys || "").split(/\s+/)) {
      if (key) this.buttons.set(key === "Space" ? " " : key, button);
    }
  }

  /** Listen on the document: `answer(button)`, `undo()`, and `done()` while `doneShown()`. */
  listen({ answer, undo, done, doneShown }) {
    document.addEventListener("keydown", (event) => {
      if (event.defaultPrevented || event.altKey || event.ctrlKey || event.metaKey || event.isComposing) return;
      const target = event.target;
      if (target instanceof HTMLElement && (target.isContentEditable || /^(INPUT|TEXTAREA|SELECT)$/.test(target.tagName))) {
        return;
      }
      // A focused button keeps its own Space and Enter (keyboard users activate it that way).
      if (target instanceof HTMLButtonElement && (event.key === " " || event.key === "Enter")) return;
      if (event.key === "Backspace") {
        event.preventDefault();
        if (!event.repeat) undo();
        return;
      }
      if (event.key === "Enter" && doneShown()) {
        event.preventDefault();
        if (!event.repeat) done(); // Start / Continue
        return;
      }
      const button = this.buttons.get(event.key);
      if (!button) return;
      event.preventDefault();
      if (!event.repeat) answer(button);
    });
  }
}

/** A click or tap. A pointer click leaves no focus behind, so a later Space is not a click. */
export function onTap(button, action) {
  button.addEventListener("click", (event) => {
    if (event.detail > 0 && event.currentTarget instanceof HTMLElement) event.currentTarget.blur();
    action();
  });
}
