"""One participant's whole study in a real headless Chromium, by the keyboard, with conditions
a few seconds long; then the researcher logs in, downloads the export, and finds in it exactly
what the participant gave.

consent → sample videos → practice → condition 1 (rating) → NASA-TLX → break → practice →
condition 2 (preference) → NASA-TLX → comparison → thanks. The labelling page's keys give
every label (digits, Backspace to undo, S to skip; arrows, = and Space for pairs) and Enter
moves on wherever the page offers it (Continue on consent, Start, Continue after "Time is up"
and after the break). The questionnaires offer no keys of their own, so they are answered as a
keyboard user would: Space on a radio point and the arrow keys to move along the scale.
Every wait is on the page's state (a clip playing, a heading, an enabled button), none on a
fixed sleep.
"""

from __future__ import annotations

import csv
import io
import random
import re
import zipfile
from dataclasses import dataclass
from datetime import datetime, timedelta

import pytest
from playwright.sync_api import Browser, Page, Response, expect
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition
from app.experiments import balancing, forms, samples
from app.experiments.service import create_experiment
from app.export import tables as export_tables
from tests.app.conftest import PASSWORD, set_test_password
from tests.browser.conftest import TIMEOUT_MS, Rater, open_page
from tests.conftest import CLASSES, add_preference_queries, add_rating_queries

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]

CONDITION_SECONDS = 6  # the keys below take about a second; time to spare on a loaded machine
BREAK_SECONDS = 1.5
PRACTICE_QUERIES = 2
QUERIES_PER_RUN = 10
STAGES = ["consent", "samples", "practice", "condition", "questionnaire", "break", "practice", "condition",
          "questionnaire", "questionnaire", "thanks"]  # fmt: skip
TLX = [4, 8]  # the stage index of the questionnaire after each condition
COMPARISON, THANKS = 9, 10
CONDITION_NAMES = {"rating": "rating-4", "preference": "preference"}

# Keys pressed in each kind of condition, and the label each makes (None: Backspace, an undo).
PRACTICE_KEYS = {
    "rating": [("2", {"rating": 1}), ("4", {"rating": 3})],
    "preference": [("ArrowLeft", {"preference": 0.0}), ("=", {"preference": 0.5})],
}
CONDITION_KEYS = {
    "rating": [("3", {"rating": 2}), ("1", {"rating": 0}), ("Backspace", None), ("4", {"rating": 3}),
               ("s", {"skipped": True})],
    "preference": [("ArrowRight", {"preference": 1.0}), ("Space", {"cant_tell": True}),
                   ("ArrowLeft", {"preference": 0.0})],
}  # fmt: skip
TLX_ANSWERS = [
    {"mental_demand": 7, "physical_demand": 1, "temporal_demand": 12, "performance": 5, "effort": 9,
     "frustration": 3},
    {"mental_demand": 11, "physical_demand": 2, "temporal_demand": 15, "performance": 8, "effort": 13,
     "frustration": 6},
]  # fmt: skip
WHY = 'Rating was quicker, and "equal" was hard to judge.'


@dataclass
class Given:
    """One label as the participant gave it on the page."""

    query_id: int
    condition: str
    practice: bool
    rating: int | None = None
    preference: float | None = None
    cant_tell: bool = False
    skipped: bool = False
    undone: bool = False

    def exported(self, code: str) -> dict[str, str]:
        """The columns of labels.csv this label must have."""
        return {
            "participant_code": code, "condition": self.condition, "query_id": str(self.query_id),
            "rating": "" if self.rating is None else str(self.rating),
            "rating_label": "" if self.rating is None else CLASSES[self.rating],
            "preference": "" if self.preference is None else str(self.preference),
            "cant_tell": str(self.cant_tell).lower(),
            "skipped": str(self.skipped).lower(), "practice": str(self.practice).lower(),
            "undone": str(self.undone).lower(),
        }  # fmt: skip


PRACTICE_OVER = "the practice round is finished"
TIME_UP = "time is up for this condition: no more labels are accepted"


def conflict(response: Response) -> tuple[str, str, str]:
    """A 409 the page got: method, the path after the participant's API base, the server's detail."""
    path = re.sub(r"^.*/api/participant/[^/]+", "", response.url)
    try:
        detail = str(response.json().get("detail"))
    except Exception:  # noqa: BLE001 - not JSON: kept whole, and the check above fails on it
        detail = response.text()
    return response.request.method, path, detail


def make_study(session_factory: sessionmaker[Session], real_segment, real_clip) -> tuple[int, str]:  # type: ignore[no-untyped-def]
    """An experiment made through the researcher's services, one participant, clips queued in both runs."""
    with session_factory() as session:
        data = forms.ExperimentIn(
            name="Keyboard study", env_id="HalfCheetah-v5", instructions="Run **forward**, fast.",
            conditions=[RatingCondition(n_classes=4, class_labels=tuple(CLASSES)), PreferenceCondition()],
            condition_minutes=CONDITION_SECONDS / 60, break_minutes=BREAK_SECONDS / 60,
            practice_queries=PRACTICE_QUERIES,
        )  # fmt: skip
        experiment = create_experiment(session, data=data)
        samples.add_sample(session, experiment=experiment, video=real_clip.video, desired=True, caption="Forward.")
        (participant,) = balancing.add_participants(session, experiment=experiment, n=1, rng=random.Random(1))
        for assignment in participant.assignments:
            add = add_rating_queries if assignment.run.feedback_kind == "rating" else add_preference_queries
            add(session, run_id=assignment.run_id, segment=real_segment, clip=real_clip, n=QUERIES_PER_RUN)
        return experiment.id, participant.token


# Deferred scripts have run (their key handlers are there) once the document is complete.
READY_JS = "() => document.readyState === 'complete'"


def heading(page: Page, name: str, timeout: float = TIMEOUT_MS) -> None:
    """Wait for the page with this heading, and for its scripts, before any key is pressed."""
    expect(page.get_by_role("heading", name=name)).to_be_visible(timeout=timeout)
    page.wait_for_function(READY_JS)


def press_labels(rater: Rater, keys: list[tuple[str, dict | None]], condition: str, practice: bool) -> list[Given]:
    """Press each key once the page shows a clip to answer; what was given, in order."""
    given: list[Given] = []
    answered: int | None = None  # the query answered last: the next key waits for another one
    for key, label in keys:
        if label is None:  # Backspace: the last label is undone and its clip comes back
            last = next(g for g in reversed(given) if not g.undone)
            rater.page.keyboard.press(key)
            last.undone = True
            rater.wait_query(last.query_id)
            answered = None  # the clip on screen now is the one to answer again
            continue
        shown = rater.wait_playing(previous=answered)
        rater.page.keyboard.press(key)
        given.append(Given(shown, condition, practice, **label))
        answered = shown
    return given


def answer_tlx(page: Page, answers: dict[str, int]) -> None:
    heading(page, "How was that task?")
    for item, value in answers.items():
        page.locator(f'#item-{item} input[value="1"]').focus()
        page.keyboard.press("Space")  # checks the first point
        for _ in range(value - 1):
            page.keyboard.press("ArrowRight")  # the next point, checked
        expect(page.locator(f'#item-{item} input[value="{value}"]')).to_be_checked(timeout=TIMEOUT_MS)
    page.get_by_role("button", name="Submit").focus()
    page.keyboard.press("Enter")


def download_export(browser: Browser, base_url: str, experiment_id: int) -> dict[str, list[dict[str, str]]]:
    """Log in as the researcher and download the zip from the experiment's page: table -> rows."""
    context = browser.new_context(base_url=base_url, accept_downloads=True)
    try:
        page = context.new_page()
        page.set_default_timeout(TIMEOUT_MS)
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto("/login")
        page.get_by_label("Username").fill("researcher")
        page.get_by_label("Password").fill(PASSWORD)
        page.keyboard.press("Enter")
        page.wait_for_url(re.compile(r"/$"))
        page.goto(f"/experiments/{experiment_id}")
        with page.expect_download() as download:
            page.get_by_role("link", name="all (zip)").click()
        data = download.value.path().read_bytes()  # before the context goes, and its downloads with it
        assert errors == []
    finally:
        context.close()
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        return {
            name.removesuffix(".csv"): list(csv.DictReader(io.StringIO(archive.read(name).decode("utf-8"))))
            for name in archive.namelist()
        }


def test_one_participant_by_keyboard_and_the_export_holds_exactly_their_labels_and_answers(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    experiment_id, token = make_study(session_factory, real_segment, real_clip)
    given: list[Given] = []
    counters: list[str] = []  # the page's "Labels given" at the end of each condition
    kinds: list[str] = []  # the participant's condition order
    with open_page(browser, live_server, token) as rater:
        page = rater.open().page
        conflicts: list[tuple[str, str, str]] = []  # (method, path, detail) of each 409 the page got
        page.on("response", lambda r: conflicts.append(conflict(r)) if r.status == 409 else None)
        progress = page.locator(".study-progress")

        heading(page, "Welcome")
        expect(progress).to_contain_text(f"Step 1 of {len(STAGES)}", timeout=TIMEOUT_MS)
        page.get_by_label("I have read the above and agree to take part.").focus()
        page.keyboard.press("Space")  # ticks the box
        page.keyboard.press("Enter")  # = Continue

        heading(page, "What to look for")
        page.keyboard.press("Enter")  # = Start

        for position in range(2):
            # Practice: the banner counts down; after the last label, "Practice done" and Enter = Start.
            expect(page.locator("#practice-banner")).to_be_visible(timeout=TIMEOUT_MS)
            kind = page.get_attribute("#rater", "data-kind") or ""
            kinds.append(kind)
            condition = CONDITION_NAMES[kind]
            given += press_labels(rater, PRACTICE_KEYS[kind], condition, practice=True)
            heading(page, "Practice done")
            page.keyboard.press("Enter")

            # The condition: its countdown runs from the server's clock; labels by keys; then
            # "Time is up" by itself, and Enter = Continue.
            expect(page.locator("#countdown")).to_have_text(re.compile(r"^0:0\d$"), timeout=TIMEOUT_MS)
            expect(page.locator("#practice-banner")).to_have_count(0, timeout=TIMEOUT_MS)
            given += press_labels(rater, CONDITION_KEYS[kind], condition, practice=False)
            rater.wait_sent()
            heading(page, "Time is up", timeout=CONDITION_SECONDS * 1000 + TIMEOUT_MS)
            counters.append(page.inner_text("#counter"))
            page.keyboard.press("Enter")

            answer_tlx(page, TLX_ANSWERS[position])
            if position == 0:
                heading(page, "Take a break")
                expect(page.get_by_role("button", name="Continue")).to_be_enabled(
                    timeout=BREAK_SECONDS * 1000 + TIMEOUT_MS
                )
                page.keyboard.press("Enter")  # = Continue

        # The comparison: a radio by Space for each question, the free text typed.
        heading(page, "Comparing the two tasks")
        first, second = kinds  # as questionnaires name conditions that differ in kind
        comparison = {"more_demanding": second, "more_difficult": "no difference", "more_insecure": second,
                      "more_discouraged": "no difference", "more_successful": first, "preferred": first}  # fmt: skip
        for item, value in comparison.items():
            page.locator(f'#item-{item} input[value="{value}"]').focus()
            page.keyboard.press("Space")
            expect(page.locator(f'#item-{item} input[value="{value}"]')).to_be_checked(timeout=TIMEOUT_MS)
        page.locator("#item-why textarea").focus()
        page.keyboard.type(WHY)
        page.get_by_role("button", name="Submit").focus()
        page.keyboard.press("Enter")

        heading(page, "Thank you!")
        expect(progress).to_contain_text(f"Step {len(STAGES)} of {len(STAGES)}", timeout=TIMEOUT_MS)
        # The page may ask for a next clip just as a practice round or a condition ends; the
        # server's 409 says so. Never a label refused: every key press above was stored.
        assert set(conflicts) <= {("GET", "/next", PRACTICE_OVER), ("GET", "/next", TIME_UP)}, conflicts
        rater.ignore_errors("status of 409")

    assert sorted(kinds) == ["preference", "rating"]
    set_test_password(session_factory)
    tables = download_export(browser, live_server, experiment_id)
    assert list(tables) == list(export_tables.TABLES)

    # labels.csv: exactly the labels given, in the order given, with their values and flags.
    (code,) = {row["participant_code"] for row in tables["sessions"]}
    columns = list(given[0].exported(code))
    exported = [{c: (str(bool(row["undone_at"])).lower() if c == "undone" else row[c]) for c in columns}
                for row in tables["labels"]]  # fmt: skip
    assert exported == [g.exported(code) for g in given]

    # questionnaires.csv: exactly the answers given, a row per item, each after its condition.
    (session_row,) = tables["sessions"]
    run_ids = [session_row[f"condition_{i}_run_id"] for i in (1, 2)]
    expected = [
        [code, "nasa-tlx", str(TLX[i]), run_ids[i], CONDITION_NAMES[kinds[i]], item, str(value)]
        for i in range(2) for item, value in TLX_ANSWERS[i].items()
    ] + [
        [code, "comparison", str(COMPARISON), "", "", item, value]
        for item, value in {**comparison, "why": WHY}.items()
    ]  # fmt: skip
    assert [[row[c] for c in list(row)[:-1]] for row in tables["questionnaires"]] == expected

    # sessions.csv: the order, each condition's time window, labels given and their rate.
    assert session_row["stage_index"] == str(THANKS)
    assert session_row["condition_order"] == ";".join(CONDITION_NAMES[k] for k in kinds)
    for i, kind in enumerate(kinds, start=1):
        real = [g for g in given if g.condition == CONDITION_NAMES[kind] and not g.practice and not g.undone]
        labels, skipped = sum(not g.skipped for g in real), sum(g.skipped for g in real)
        column = {name.removeprefix(f"condition_{i}_"): value for name, value in session_row.items()}
        assert (column["condition"], column["labels"], column["skipped"]) == (
            CONDITION_NAMES[kind], str(labels), str(skipped)
        )
        assert counters[i - 1] == str(labels)  # what the participant's own counter said
        started, ends, finished = (datetime.fromisoformat(column[c]) for c in ("started_at", "ends_at", "finished_at"))
        assert ends - started == timedelta(seconds=CONDITION_SECONDS) and finished >= ends
        assert column["labels_per_minute"] == str(labels / (CONDITION_SECONDS / 60))
