// The study's non-labelling stages: consent, sample videos, questionnaires, the break.
// Opening the page starts the participant (POST start, safe to repeat: the GET of the page only
// reads, so a link preview starts nothing). Every action is a JSON POST with the stage index it
// leaves, so a retry is harmless; after each, the page reloads and the server decides what to
// show. The server's refusals are told apart by their error `code` (retry.js, shared with the
// labelling page).

import { readError, retryable, send as request, sleep, untilAnswered } from "./retry.js";

(() => {
  const root = document.getElementById("study");
  if (!root) return;
  const api = root.dataset.api;
  const fromStage = Number(root.dataset.stage);
  const problem = document.getElementById("problem");
  const advanceButton = document.querySelector("[data-advance]");
  const consent = document.getElementById("consent-form");
  const questionnaire = document.getElementById("questionnaire-form");
  const ATTEMPTS = 5;
  let busy = false;

  function showProblem(message) {
    problem.textContent = message;
    problem.hidden = false;
  }

  function hideProblem() {
    problem.hidden = true;
    problem.textContent = "";
  }

  // POST start once the page is open; every other POST waits for it. A closed study or a
  // wrong link shows the server's page for it on a reload.
  const started = (async () => {
    const response = await untilAnswered(() => request(`${api}/start`, "POST"), { attempts: ATTEMPTS });
    if (response && !response.ok) {
      const error = await readError(response);
      if (error.code === "study_closed" || error.code === "participant_not_found") window.location.reload();
    }
  })();

  // The buttons that send: inert (but still focusable) while a request is out.
  function setBusy(value) {
    busy = value;
    for (const button of root.querySelectorAll("button[type=submit], [data-advance]")) {
      if (value) button.setAttribute("aria-disabled", "true");
      else button.removeAttribute("aria-disabled");
    }
    root.setAttribute("aria-busy", String(value));
  }

  // POST `body` (with from_stage) to `path`. On success the page reloads; otherwise this
  // resolves to the server's ApiError ({status, code, message, fields}; status 0: the server
  // could not be reached). Network errors and busy answers are retried; so is a refusal whose
  // code is in `retryCodes` (e.g. the server's clock a moment behind the page's countdown).
  async function post(path, body, { retryCodes = [] } = {}) {
    await started;
    for (let attempt = 1; ; attempt += 1) {
      const response = await untilAnswered(() => request(api + path, "POST", { from_stage: fromStage, ...body }), {
        attempts: ATTEMPTS,
        onRetry: (busyAnswer) => {
          if (!busyAnswer) showProblem("The connection dropped. Trying again…");
        },
      });
      if (response === null || retryable(response.status)) return { status: 0, code: "", message: "" };
      if (response.ok) {
        window.location.reload();
        return null;
      }
      const error = await readError(response);
      if (retryCodes.includes(error.code) && attempt < ATTEMPTS) {
        await sleep(1000);
        continue;
      }
      return error;
    }
  }

  // Send, and say what went wrong if it did not work. `onRejected` may handle a 4xx itself
  // (it returns true then).
  async function send(path, body, { retryCodes = [], onRejected = null, refocus = null } = {}) {
    if (busy) return;
    setBusy(true);
    hideProblem();
    const failure = await post(path, body, { retryCodes });
    if (failure === null) return; // reloading
    setBusy(false);
    if (failure.status === 0) {
      showProblem("The server cannot be reached. Please wait a moment and try again.");
    } else if (failure.code === "stage_mismatch" || failure.code === "study_closed") {
      // Another tab moved on: show where the participant is now.
      showProblem("This page is out of date. Loading the current step…");
      setTimeout(() => window.location.reload(), 1500);
      return;
    } else if (onRejected && onRejected(failure)) {
      return; // it said what is wrong, and where
    } else {
      showProblem(failure.message || "That did not work; please check your answers.");
    }
    if (refocus) refocus.focus();
  }

  if (advanceButton) {
    advanceButton.addEventListener("click", () => {
      if (advanceButton.disabled) return;
      const options = { refocus: advanceButton };
      if (root.dataset.kind === "break") options.retryCodes = ["break_not_over"];
      send("/advance", {}, options);
    });
  }

  // Enter moves on (Start, Continue) unless the focus is on a control with its own Enter.
  document.addEventListener("keydown", (event) => {
    if (event.key !== "Enter" || event.defaultPrevented || event.isComposing) return;
    if (event.ctrlKey || event.metaKey || event.altKey || event.shiftKey) return;
    const target = event.target instanceof Element ? event.target : null;
    const inConsent = consent && target && consent.contains(target);
    if (inConsent && target.matches("input[type=checkbox]")) {
      event.preventDefault();
      if (!event.repeat) consent.querySelector("button[type=submit]").click(); // with the form's checks
      return;
    }
    if (target && target.closest("a, button, input, select, textarea, summary, [contenteditable]")) return;
    if (advanceButton) {
      event.preventDefault();
      if (!event.repeat && !advanceButton.disabled) advanceButton.click();
    } else if (consent) {
      event.preventDefault();
      if (!event.repeat) consent.querySelector("button[type=submit]").click();
    }
  });

  if (consent) {
    consent.addEventListener("submit", (event) => {
      event.preventDefault();
      send("/consent", { consent: consent.elements.consent.checked }, {
        refocus: consent.querySelector("button[type=submit]"),
      });
    });
  }

  if (questionnaire) setUpQuestionnaire(questionnaire);

  function setUpQuestionnaire(form) {
    const items = [...form.querySelectorAll("fieldset[data-item]")];
    const byId = new Map(items.map((item) => [item.dataset.item, item]));
    let missingShown = false; // the problem line lists missing answers (and is kept up to date)

    const promptOf = (item) => item.querySelector(".item-prompt-text").textContent.trim();
    const numberOf = (item) => items.indexOf(item) + 1;

    function value(item) {
      if (item.dataset.kind === "text") return item.querySelector("textarea").value;
      const checked = item.querySelector("input:checked");
      if (!checked) return null;
      return item.dataset.kind === "likert" ? Number(checked.value) : checked.value;
    }

    function isAnswered(item) {
      const answer = value(item);
      return answer !== null && String(answer).trim() !== "";
    }

    function mark(item, message) {
      const error = item.querySelector(".item-error");
      error.textContent = message;
      error.hidden = false;
      item.classList.add("is-missing");
      item.setAttribute("aria-describedby", error.id);
      for (const input of item.querySelectorAll("input, textarea")) input.setAttribute("aria-invalid", "true");
    }

    function unmark(item) {
      const error = item.querySelector(".item-error");
      error.hidden = true;
      error.textContent = "";
      item.classList.remove("is-missing");
      item.removeAttribute("aria-describedby");
      for (const input of item.querySelectorAll("[aria-invalid]")) input.removeAttribute("aria-invalid");
    }

    function focusItem(item) {
      const target = item.querySelector("input:checked") || item.querySelector("input, textarea");
      const reduce = window.matchMedia("(prefers-reduced-motion: reduce)").matches;
      item.scrollIntoView({ block: "center", behavior: reduce ? "auto" : "smooth" });
      if (target) target.focus({ preventScroll: true });
    }

    function describeMissing(missing) {
      const named = missing.map((item) => `${numberOf(item)}. “${promptOf(item)}”`);
      if (missing.length === 1) return `Please answer question ${named[0]}`;
      return `Please answer these ${missing.length} questions: ${named.join("; ")}`;
    }

    const messageFor = (item) =>
      item.dataset.kind === "text" ? "Please write an answer here." : "Please choose an answer.";

    // Answering a marked item clears its mark, and the list of what is still missing follows.
    form.addEventListener("input", (event) => {
      const item = event.target instanceof Element ? event.target.closest("fieldset[data-item]") : null;
      if (!item || !item.classList.contains("is-missing") || !isAnswered(item)) return;
      unmark(item);
      if (!missingShown) return;
      const still = items.filter((i) => i.classList.contains("is-missing"));
      if (still.length === 0) {
        missingShown = false;
        hideProblem();
      } else {
        problem.textContent = describeMissing(still);
      }
    });

    // The server's own checks, item by item: {item id: {code, message}}.
    function onRejected(failure) {
      if (failure.code !== "invalid_answers" || !failure.fields) return false;
      const marked = [];
      for (const [id, refusal] of Object.entries(failure.fields)) {
        const item = byId.get(id);
        if (!item) continue;
        mark(item, refusal.code === "answer_required" ? messageFor(item) : `Please check this answer: ${refusal.message}.`);
        marked.push(item);
      }
      if (marked.length === 0) return false;
      missingShown = true;
      showProblem(describeMissing(marked));
      focusItem(marked[0]);
      return true;
    }

    form.addEventListener("submit", (event) => {
      event.preventDefault();
      if (busy) return;
      items.forEach(unmark);
      const missing = items.filter((item) => "required" in item.dataset && !isAnswered(item));
      if (missing.length > 0) {
        for (const item of missing) mark(item, messageFor(item));
        missingShown = true;
        showProblem(describeMissing(missing));
        focusItem(missing[0]);
        return;
      }
      missingShown = false;
      const answers = {};
      for (const item of items) {
        const answer = value(item);
        if (answer !== null) answers[item.dataset.item] = answer;
      }
      send("/questionnaire", { answers }, { onRejected, refocus: form.querySelector("button[type=submit]") });
    });
  }

  // Countdown from the server's seconds-left (not the browser's clock).
  const countdown = document.getElementById("countdown");
  let endsAt = null;
  let timer = null;
  const tick = () => {
    clearTimeout(timer);
    const left = Math.max(0, Math.ceil((endsAt - performance.now()) / 1000));
    countdown.textContent = `${Math.floor(left / 60)}:${String(left % 60).padStart(2, "0")}`;
    if (left === 0) {
      root.classList.add("is-over");
      const status = document.getElementById("break-status");
      if (status) status.textContent = "The break is over. Continue when you are ready.";
      if (advanceButton) {
        advanceButton.disabled = false;
        if (document.activeElement === document.body) advanceButton.focus({ preventScroll: true });
      }
      return;
    }
    // Next at the turn of the second.
    timer = setTimeout(tick, Math.min(500, ((endsAt - performance.now()) % 1000) + 20));
  };
  if (countdown && root.dataset.secondsLeft !== undefined) {
    endsAt = performance.now() + Number(root.dataset.secondsLeft) * 1000;
    tick();
  }

  // Shown again after a while (another tab, a phone asleep): the participant may have moved on
  // elsewhere, and the page's clock may have drifted from the server's, so ask the server. Not
  // on a questionnaire, where a reload would lose the answers given so far.
  document.addEventListener("visibilitychange", async () => {
    if (document.visibilityState !== "visible" || busy || questionnaire) return;
    let stage;
    try {
      const response = await request(`${api}/stage`);
      if (!response.ok) return;
      stage = await response.json();
    } catch (error) {
      return; // offline: keep going by the page's clock
    }
    if (stage.index !== fromStage) {
      window.location.reload();
    } else if (endsAt !== null && typeof stage.seconds_left === "number" && !root.classList.contains("is-over")) {
      endsAt = performance.now() + stage.seconds_left * 1000;
      tick();
    }
  });
})();
