// The study's non-labelling stages: consent, sample videos, questionnaires, the break.
// Every action is a JSON POST with the stage index it leaves, so a retry is harmless;
// after each, the page reloads and the server decides what to show.
"use strict";

(() => {
  const root = document.getElementById("study");
  if (!root) return;
  const api = root.dataset.api;
  const fromStage = Number(root.dataset.stage);
  const problem = document.getElementById("problem");

  function showProblem(message) {
    problem.textContent = message;
    problem.hidden = false;
  }

  async function post(path, body) {
    for (let attempt = 0; attempt < 5; attempt += 1) {
      let response;
      try {
        response = await fetch(api + path, {
          method: "POST",
          headers: { "Content-Type": "application/json" },
          body: JSON.stringify({ from_stage: fromStage, ...body }),
        });
      } catch (error) {
        await new Promise((r) => setTimeout(r, 1000 * (attempt + 1)));
        continue;
      }
      if (response.ok) {
        window.location.reload();
        return;
      }
      if (response.status === 503) {
        const wait = Number(response.headers.get("Retry-After") || 1);
        await new Promise((r) => setTimeout(r, wait * 1000));
        continue;
      }
      const data = await response.json().catch(() => ({}));
      showProblem(typeof data.detail === "string" ? data.detail : "That did not work; please check your answers.");
      return;
    }
    showProblem("The server cannot be reached. Please wait a moment and try again.");
  }

  for (const button of document.querySelectorAll("[data-advance]")) {
    button.addEventListener("click", () => post("/advance", {}));
  }

  const consent = document.getElementById("consent-form");
  if (consent) {
    consent.addEventListener("submit", (event) => {
      event.preventDefault();
      post("/consent", { consent: consent.elements.consent.checked });
    });
  }

  const questionnaire = document.getElementById("questionnaire-form");
  if (questionnaire) {
    questionnaire.addEventListener("submit", (event) => {
      event.preventDefault();
      const answers = {};
      for (const fieldset of questionnaire.querySelectorAll("fieldset[data-item]")) {
        const id = fieldset.dataset.item;
        if (fieldset.dataset.kind === "text") {
          answers[id] = fieldset.querySelector("textarea").value;
        } else {
          const checked = fieldset.querySelector("input:checked");
          if (!checked) continue;
          answers[id] = fieldset.dataset.kind === "likert" ? Number(checked.value) : checked.value;
        }
      }
      post("/questionnaire", { answers });
    });
  }

  // Countdown from the server's seconds-left (not the browser's clock).
  const countdown = document.getElementById("countdown");
  if (countdown && root.dataset.secondsLeft !== undefined) {
    const endsAt = performance.now() + Number(root.dataset.secondsLeft) * 1000;
    const button = document.querySelector("[data-advance]");
    const tick = () => {
      const left = Math.max(0, Math.round((endsAt - performance.now()) / 1000));
      countdown.textContent = `${Math.floor(left / 60)}:${String(left % 60).padStart(2, "0")}`;
      if (left === 0) {
        if (button) button.disabled = false;
        return;
      }
      setTimeout(tick, 500);
    };
    tick();
  }
})();
