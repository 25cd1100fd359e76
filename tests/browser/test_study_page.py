"""The labelling page inside a study, in a real headless Chromium: the practice round with its
banner and Start button, and a timed condition with its countdown, "Time is up" and Continue."""

from __future__ import annotations

import re
import uuid

import httpx
import pytest
from playwright.sync_api import Browser, Route, expect  # noqa: E402
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.experiments.records import assign, create_participant, create_run
from app.models import Experiment, Participant
from tests.app.participants.test_flow import shift_clock
from tests.browser.conftest import (
    PHONE,
    SCREENSHOTS,
    TIMEOUT_MS,
    assert_controls_on_screen,
    labels_of,
    open_page,
)
from tests.conftest import CLASSES, add_preference_queries, add_rating_queries

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]

# consent, samples, practice, condition, questionnaire, thanks
PRACTICE, CONDITION, QUESTIONNAIRE = 2, 3, 4
PRACTICE_QUERIES = 2


def make_participant(
    session_factory: sessionmaker[Session], real_segment, real_clip, minutes: float = 30, preference: bool = False
) -> str:
    """A study with one condition (4-class rating, or preference), a practice round and a
    questionnaire after it."""
    condition = PreferenceCondition() if preference else RatingCondition(n_classes=4, class_labels=tuple(CLASSES))
    add_queries = add_preference_queries if preference else add_rating_queries
    with session_factory() as session:
        experiment = Experiment(
            name="study", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions([condition]),
            flow="study", practice_queries=PRACTICE_QUERIES, condition_minutes=minutes, break_minutes=0,
            questionnaire_after_condition="nasa-tlx", questionnaire_final=None,
        )
        session.add(experiment)
        session.flush()
        participant = create_participant(session, experiment=experiment)
        run = create_run(session, experiment=experiment, condition=condition)
        assign(session, participant=participant, run=run, position=0)
        add_queries(session, run_id=run.id, segment=real_segment, clip=real_clip, n=8)
        session.commit()
        return participant.token


def go_to(base_url: str, token: str, stage: int) -> None:
    """Through consent and samples to the practice round, and through it to the condition."""
    with httpx.Client(base_url=base_url) as http:
        assert http.get(f"/p/{token}").status_code == 200
        api = f"/api/participant/{token}"
        assert http.post(f"{api}/consent", json={"from_stage": 0, "consent": True}).status_code == 200
        assert http.post(f"{api}/advance", json={"from_stage": 1}).json()["index"] == PRACTICE
        if stage == CONDITION:
            for _ in range(PRACTICE_QUERIES):
                query = http.get(f"{api}/next").json()
                body = {"id": uuid.uuid4().hex, "query_id": query["query_id"], "rating": 1}
                assert http.post(f"{api}/labels", json=body).status_code == 201
            assert http.post(f"{api}/advance", json={"from_stage": PRACTICE}).json()["index"] == CONDITION


def stage_index(session_factory: sessionmaker[Session], token: str) -> int:
    with session_factory() as session:
        return session.scalars(select(Participant.stage_index).where(Participant.token == token)).one()


def test_practice_round_shows_a_banner_and_start_moves_on_to_the_condition(
    browser: Browser,
    live_server: str,
    session_factory: sessionmaker[Session],
    real_segment,
    real_clip,
) -> None:
    token = make_participant(session_factory, real_segment, real_clip)
    go_to(live_server, token, PRACTICE)
    with open_page(browser, live_server, token) as rater:
        page = rater.open().page
        banner = page.locator("#practice-banner")
        expect(banner).to_be_visible()
        expect(banner).to_have_text(re.compile(r"Practice round — these labels are not used for training:\s+2 left"))
        expect(page.locator("#countdown")).to_have_count(0)  # practice is not timed
        first = rater.wait_playing()
        page.wait_for_timeout(300)
        page.screenshot(path=str(SCREENSHOTS / "participant-practice.png"))

        page.keyboard.press("2")
        rater.wait_playing(previous=first)
        expect(page.locator("#practice-left")).to_have_text("1")
        page.keyboard.press("3")
        expect(page.get_by_role("heading", name="Practice done")).to_be_visible()
        expect(page.locator("#practice-left")).to_have_text("0")
        start = page.get_by_role("button", name="Start")
        expect(start).to_be_visible()
        page.keyboard.press("1")  # the practice round is over: nothing more to label
        rater.wait_sent()
        labels = labels_of(session_factory, token)
        assert [(x.rating, x.practice) for x in labels] == [(1, True), (2, True)]
        assert stage_index(session_factory, token) == PRACTICE
        page.screenshot(path=str(SCREENSHOTS / "participant-practice-done.png"))

        page.keyboard.press("Enter")  # = Start
        countdown = page.locator("#countdown")
        expect(countdown).to_have_text(re.compile(r"^(29:5\d|30:00)$"), timeout=TIMEOUT_MS)
        assert stage_index(session_factory, token) == CONDITION
        expect(page.locator("#practice-banner")).to_have_count(0)
        expect(page.locator("#counter")).to_have_text("0")  # practice labels are not counted here
        shown = rater.wait_playing()
        page.keyboard.press("4")
        rater.wait_playing(previous=shown)
        rater.wait_sent()
        last = labels_of(session_factory, token)[-1]
        assert (last.query_id, last.rating, last.practice) == (shown, 3, False)
        rater.ignore_errors("409")  # the API's "practice round is finished"


def test_when_the_server_says_time_is_up_keys_store_nothing_and_continue_moves_on(
    browser: Browser,
    live_server: str,
    session_factory: sessionmaker[Session],
    real_segment,
    real_clip,
) -> None:
    token = make_participant(session_factory, real_segment, real_clip)
    go_to(live_server, token, CONDITION)
    with open_page(browser, live_server, token) as rater:
        page = rater.open().page
        expect(page.locator("#countdown")).to_have_text(re.compile(r"^(29:5\d|30:00)$"))
        first = rater.wait_playing()
        page.keyboard.press("1")
        rater.wait_playing(previous=first)
        rater.wait_sent()
        assert len(labels_of(session_factory, token)) == PRACTICE_QUERIES + 1

        shift_clock(session_factory, token, 31)  # the condition ended a minute ago
        page.keyboard.press("2")
        expect(page.get_by_role("heading", name="Time is up")).to_be_visible()
        expect(page.locator("#rater")).to_have_attribute("data-state", "time-up")
        expect(page.locator("#countdown")).to_have_text("0:00")
        for key in ["3", "s", "Backspace", "1"]:
            page.keyboard.press(key)
        rater.wait_sent()
        assert len(labels_of(session_factory, token)) == PRACTICE_QUERIES + 1
        assert all(x.undone_at is None for x in labels_of(session_factory, token))
        page.screenshot(path=str(SCREENSHOTS / "participant-time-up.png"))

        page.get_by_role("button", name="Continue").click()
        expect(page.locator("#questionnaire-form")).to_be_visible()
        assert stage_index(session_factory, token) == QUESTIONNAIRE
        rater.ignore_errors("409")


def test_the_countdown_runs_out_by_itself(
    browser: Browser,
    live_server: str,
    session_factory: sessionmaker[Session],
    real_segment,
    real_clip,
) -> None:
    token = make_participant(session_factory, real_segment, real_clip, minutes=0.1)  # six seconds
    go_to(live_server, token, CONDITION)
    with open_page(browser, live_server, token) as rater:
        page = rater.open().page
        expect(page.locator("#countdown")).to_have_text(re.compile(r"^0:0[1-6]$"))
        rater.wait_playing()
        expect(page.get_by_role("heading", name="Time is up")).to_be_visible(timeout=TIMEOUT_MS)
        expect(page.locator("#countdown")).to_have_text("0:00")
        expect(page.locator("#rater button.answer").first).to_be_hidden()
        page.keyboard.press("2")
        rater.wait_sent()
        assert len(labels_of(session_factory, token)) == PRACTICE_QUERIES  # only the practice ones

        # The server's clock may be a moment behind: "still running" is retried for a while.
        advances: list[str] = []

        def early(route: Route) -> None:
            advances.append(route.request.post_data or "")
            if len(advances) <= 2:
                route.fulfill(status=409, json={"detail": "this condition is still running", "code": "condition_running"})
            else:
                route.continue_()

        page.route("**/api/participant/*/advance", early)
        page.get_by_role("button", name="Continue").click()
        expect(page.locator("#questionnaire-form")).to_be_visible()
        assert stage_index(session_factory, token) == QUESTIONNAIRE
        assert len(advances) == 3 and all('"from_stage":3' in a for a in advances)
        rater.ignore_errors("409")


def test_a_preference_practice_round_fits_a_phone(
    browser: Browser,
    live_server: str,
    session_factory: sessionmaker[Session],
    real_segment,
    real_clip,
) -> None:
    token = make_participant(session_factory, real_segment, real_clip, preference=True)
    go_to(live_server, token, PRACTICE)
    with open_page(browser, live_server, token, PHONE, is_mobile=True, has_touch=True) as rater:
        page = rater.open().page
        expect(page.locator("#practice-banner")).to_be_visible()
        first = rater.wait_playing()
        assert_controls_on_screen(page, PHONE["height"])
        page.get_by_role("button", name="Left is better").tap()
        rater.wait_playing(previous=first)
        expect(page.locator("#practice-left")).to_have_text("1")
        page.get_by_role("button", name="Can’t tell").tap()
        expect(page.get_by_role("heading", name="Practice done")).to_be_visible()
        rater.wait_sent()
        labels = labels_of(session_factory, token)
        assert [(x.preference, x.cant_tell, x.practice) for x in labels] == [(0.0, False, True), (None, True, True)]
        # Undo still works after the last practice label: that pair comes back.
        page.get_by_role("button", name="Undo").tap()
        rater.wait_playing()
        expect(page.locator("#practice-left")).to_have_text("1")
        rater.wait_sent()
        assert labels_of(session_factory, token)[-1].undone_at is not None
        rater.ignore_errors("409")
