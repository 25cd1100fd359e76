// The researcher's dashboard: re-fetch the JSON summary every few seconds and update the page.
//
// The page says where to fetch (data-dashboard), how often (data-refresh-s) and which rows it
// has (data-layout). The summary carries, by element key, the formatted numbers ("fields",
// for [data-key] elements), the progress bars ("progress") and the plot URLs ("plots", for
// img[data-plot]); a plot URL changes only when its picture does. When the rows change (a new
// participant, a run finishing) the page reloads. No inline script: the CSP forbids it.
(function () {
  "use strict";

  const root = document.querySelector("[data-dashboard]");
  if (!root) return;

  const url = root.dataset.dashboard;
  const layout = root.dataset.layout;
  const fast = Math.max(1, Number(root.dataset.refreshS) || 5) * 1000;
  const slow = Math.max(fast, 30000); // nothing running: look now and then
  const state = root.querySelector("[data-refresh-state]");
  let live = root.dataset.live === "true";
  let timer = null;
  let failures = 0;

  function byKey(attribute, key) {
    return root.querySelectorAll("[" + attribute + '="' + CSS.escape(key) + '"]');
  }

  function apply(summary) {
    for (const [key, text] of Object.entries(summary.fields || {})) {
      for (const element of byKey("data-key", key)) {
        if (element.tagName !== "PROGRESS" && element.textContent !== text) element.textContent = text;
      }
    }
    for (const [key, value] of Object.entries(summary.progress || {})) {
      for (const element of byKey("data-key", key)) {
        if (element.tagName === "PROGRESS") element.value = value;
      }
    }
    for (const [key, src] of Object.entries(summary.plots || {})) {
      for (const image of byKey("data-plot", key)) {
        if (image.getAttribute("src") !== src) image.setAttribute("src", src);
      }
    }
  }

  function say(text) {
    if (state && state.textContent !== text) state.textContent = text;
  }

  function schedule() {
    clearTimeout(timer);
    timer = null;
    if (document.hidden) return;
    // Back off after failures, up to a minute.
    const delay = failures ? Math.min(60000, fast * 2 ** failures) : live ? fast : slow;
    timer = setTimeout(refresh, delay);
  }

  async function refresh() {
    try {
      const response = await fetch(url, {
        headers: { Accept: "application/json" },
        credentials: "same-origin",
        cache: "no-store",
      });
      if (response.status === 401) {
        window.location.reload(); // logged out: the page itself redirects to the login
        return;
      }
      if (!response.ok) throw new Error("HTTP " + response.status);
      const summary = await response.json();
      if (summary.layout !== layout) {
        window.location.reload();
        return;
      }
      apply(summary);
      live = Boolean(summary.live);
      failures = 0;
      say(live ? "· updates every " + fast / 1000 + " s while the study runs" : "· nothing running");
    } catch (error) {
      failures += 1;
      say("· could not update (" + error.message + "); retrying");
    }
    schedule();
  }

  document.addEventListener("visibilitychange", function () {
    if (document.hidden) {
      clearTimeout(timer);
      timer = null;
    } else {
      refresh();
    }
  });

  schedule();
})();
