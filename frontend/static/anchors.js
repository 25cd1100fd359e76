/* The rating page's class anchors: `?` (or the Examples button) opens an overlay with example
 * clips of each rating class (#anchors-dialog, written by participant.html); Escape, `?` or
 * Close closes it.
 *
 * The overlay only shows: it sends nothing, and while it is open no key reaches the labelling
 * page's keys (keys.js), so nothing is answered, skipped or undone behind it. The clip on screen
 * stays where it is and the condition's clock goes on (the server keeps it; stage.js shows it).
 */

const KEY = "?";

export class AnchorsOverlay {
  constructor(dialog, openButton) {
    this.dialog = dialog;
    this.openButton = openButton;
    this.closeButton = dialog.querySelector("#anchors-close");
    this.videos = [...dialog.querySelectorAll("video")];
  }

  get isOpen() {
    return this.dialog.open;
  }

  listen() {
    this.openButton?.addEventListener("click", () => this.open());
    this.closeButton?.addEventListener("click", () => this.close());
    this.dialog.addEventListener("close", () => this.onClosed());
    // Capture, on the window: this runs before the page's own key handler on the document.
    window.addEventListener("keydown", (event) => this.onKey(event), true);
  }

  onKey(event) {
    if (event.altKey || event.ctrlKey || event.metaKey || event.isComposing) {
      if (this.isOpen) event.stopPropagation();
      return;
    }
    const target = event.target;
    const typing = target instanceof HTMLElement && (target.isContentEditable || /^(INPUT|TEXTAREA|SELECT)$/.test(target.tagName));
    if (event.key === KEY && !typing) {
      event.preventDefault();
      event.stopPropagation();
      if (!event.repeat) this.isOpen ? this.close() : this.open();
      return;
    }
    if (!this.isOpen) return;
    // Open: the overlay's own keys only (Escape closes it natively; Tab, Space and Enter work its
    // button). The labelling keys never see them.
    event.stopPropagation();
    if (event.key === "Backspace") event.preventDefault(); // (nothing to go back to here)
  }

  open() {
    if (this.isOpen) return;
    this.dialog.showModal();
    for (const video of this.videos) {
      if (video.preload === "none") video.preload = "auto";
      video.play().catch(() => {}); // muted clips may play; if not, they show their first frame
    }
  }

  close() {
    if (this.isOpen) this.dialog.close();
  }

  onClosed() {
    for (const video of this.videos) video.pause();
    // The dialog gives focus back to what had it (the Examples button, after a click): no focus
    // left on a button, so the next Space or Enter is the labelling page's again.
    if (document.activeElement === this.openButton) this.openButton.blur();
  }
}

/** Wire the overlay if the page has one; null otherwise. */
export function startAnchors(doc = document) {
  const dialog = doc.getElementById("anchors-dialog");
  if (!dialog) return null;
  const overlay = new AnchorsOverlay(dialog, doc.getElementById("anchors-open"));
  overlay.listen();
  return overlay;
}
