"""What a crowdworker sees, in a real headless Chromium: the waiting message once, below the two
video panes and never over them, with the wait the API sends and no figure when it sends none;
the practice round counted as practice ("Practice 1 of 2"), not as labels given; the consent page
with the researcher's own text."""

from __future__ import annotations

import re
from datetime import timedelta

import httpx
import pytest
from playwright.sync_api import Browser, Page, expect
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, dump_conditions
from app.experiments.records import assign, create_participant, create_run
from app.models import Experiment, Participant, Run, RunStatus, utcnow
from app.participants import flow
from app.runs import service as runs
from tests.app.conftest import PASSWORD, set_test_password
from tests.browser.conftest import DESKTOP, PHONE, TIMEOUT_MS, open_page
from tests.browser.test_study_page import PRACTICE, PRACTICE_QUERIES, go_to, make_participant
from tests.conftest import add_preference_queries
from trainer import heartbeat

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]

MINUTES_LEFT = 10


def _waiting_pair(session_factory: sessionmaker[Session], real_segment, real_clip) -> tuple[str, int]:  # type: ignore[no-untyped-def]
    """An open-flow preference study: our participant on a run of their own with one pair queued;
    another participant, in a timed condition with MINUTES_LEFT to go, on a run a live worker trains
    (so ours waits for that worker: place 1, about MINUTES_LEFT minutes). Returns our token and the
    other run's id."""
    condition = PreferenceCondition()
    now = utcnow()
    with session_factory() as session:
        experiment = Experiment(name="pairs", env_id="HalfCheetah-v5", env_kwargs={}, flow="open",
                                conditions=dump_conditions([condition]), segment_seconds=1.5, total_steps=10_000)  # fmt: skip
        session.add(experiment)
        session.flush()
        tokens, runs = [], []
        for _ in range(2):
            run = create_run(session, experiment=experiment, condition=condition)
            participant = create_participant(session, experiment=experiment)
            assign(session, participant=participant, run=run, position=0, started_at=now,
                   ends_at=now + timedelta(minutes=MINUTES_LEFT))  # fmt: skip
            session.commit()
            flow.start(session, participant=participant, now=now)
            tokens.append(participant.token)
            runs.append(run.id)
        add_preference_queries(session, run_id=runs[0], segment=real_segment, clip=real_clip, n=1)
        session.execute(update(Run).where(Run.id == runs[1]).values(status=RunStatus.running.value, worker_id="w1"))
        session.commit()
        heartbeat.beat(session, worker_id="w1", run_id=runs[1], beat_s=3600, now=now)
        return tokens[0], runs[1]


def _boxes_overlap(a: dict, b: dict) -> bool:
    return a["x"] < b["x"] + b["width"] and b["x"] < a["x"] + a["width"] and a["y"] < b["y"] + b["height"] and (
        b["y"] < a["y"] + a["height"]
    )


def _assert_said_once_below_the_panes(page: Page, text: str) -> None:
    """`text` is on the page once, visible, in the status line, and clear of both video panes."""
    shown = page.get_by_text(text, exact=False)
    expect(shown).to_have_count(1)
    expect(page.locator("#status")).to_contain_text(text)
    status = page.locator("#status").bounding_box()
    assert status is not None and status["height"] > 0
    panes = page.locator("#stage .screen")
    expect(panes).to_have_count(2)
    for i in range(2):
        pane = panes.nth(i).bounding_box()
        assert pane is not None and not _boxes_overlap(status, pane), (status, pane)
    assert page.locator(".stage-overlay-text").count() == 0  # nothing written over the clips


@pytest.mark.parametrize("viewport", [DESKTOP, PHONE], ids=["desktop", "phone"])
def test_the_waiting_message_is_shown_once_below_the_panes_with_the_apis_wait(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_segment, real_clip,  # type: ignore[no-untyped-def]
    viewport: dict,
) -> None:
    token, _ = _waiting_pair(session_factory, real_segment, real_clip)
    with open_page(browser, live_server, token, viewport=viewport) as rater:
        page = rater.open().page
        rater.wait_playing()
        page.keyboard.press("ArrowLeft")  # the only pair: now nothing is ready
        expect(page.locator("#rater")).to_have_attribute("data-state", "waiting")
        # The API's answer, asked for alongside the page's own polls: the page words its figure.
        with httpx.Client(base_url=live_server) as http:
            waiting = http.get(f"/api/participant/{token}/next")
        assert waiting.status_code == 204 and waiting.headers["Wait-Place"] == "1"
        minutes = round(int(waiting.headers["Wait-Estimate-S"]) / 60)
        assert minutes == MINUTES_LEFT
        expected = (f"Waiting for a trainer to make clips for you: you are number 1 in line, about {minutes} minutes."
                    " Your time stands still meanwhile.")  # fmt: skip
        expect(page.locator("#status")).to_have_text(expected)
        _assert_said_once_below_the_panes(page, "Waiting for a trainer")

        # The worker stops: the API sends no estimate, and the page shows no figure at all.
        with session_factory() as session:
            heartbeat.stopped(session, worker_id="w1")
        expect(page.locator("#status")).to_have_text(
            "Waiting for a trainer to make clips for you: you are number 1 in line (no trainer is running right now)."
            " Your time stands still meanwhile.",
            timeout=TIMEOUT_MS,
        )
        with httpx.Client(base_url=live_server) as http:
            assert "Wait-Estimate-S" not in http.get(f"/api/participant/{token}/next").headers
        _assert_said_once_below_the_panes(page, "Waiting for a trainer")
        assert "minute" not in page.inner_text("#status")


def test_a_run_paused_by_the_researcher_is_said_to_be_paused_not_waiting_with_no_figure(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_segment, real_clip  # type: ignore[no-untyped-def]
) -> None:
    token, _ = _waiting_pair(session_factory, real_segment, real_clip)
    with session_factory() as session:
        participant = session.scalars(select(Participant).where(Participant.token == token)).one()
        run_id = participant.assignments[0].run_id
        runs.pause(session, run=runs.get_run(session, run_id))  # a queued run: paused at once
    with open_page(browser, live_server, token) as rater:
        page = rater.open().page
        rater.wait_playing()  # the pair queued before the pause is still theirs to answer
        page.keyboard.press("ArrowLeft")
        expect(page.locator("#rater")).to_have_attribute("data-state", "waiting")
        paused = ("The study is paused by the researcher. Your time stands still and nothing you gave is lost: "
                  "keep this page open, it goes on by itself when the study resumes.")  # fmt: skip
        expect(page.locator("#status")).to_have_text(paused)
        _assert_said_once_below_the_panes(page, "The study is paused")
        assert "in line" not in page.inner_text("#rater") and "minute" not in page.inner_text("#status")
        # Resumed, with a clip: the page goes on by itself.
        with session_factory() as session:
            runs.resume(session, run=runs.get_run(session, run_id))
            add_preference_queries(session, run_id=run_id, segment=real_segment, clip=real_clip, n=1)
        rater.wait_playing()
        assert "paused" not in page.inner_text("#status")


def test_the_practice_round_counts_practice_not_labels_given(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_segment, real_clip  # type: ignore[no-untyped-def]
) -> None:
    token = make_participant(session_factory, real_segment, real_clip)
    go_to(live_server, token, PRACTICE)
    with open_page(browser, live_server, token) as rater:
        page = rater.open().page
        expect(page.locator("#counter-label")).to_have_text("Practice")
        expect(page.locator("#counter")).to_have_text(f"0 of {PRACTICE_QUERIES}")
        assert "Labels given" not in page.inner_text("#rater")
        first = rater.wait_playing()
        page.keyboard.press("2")
        rater.wait_playing(previous=first)
        expect(page.locator("#counter")).to_have_text(f"1 of {PRACTICE_QUERIES}")
        expect(page.locator("#practice-left")).to_have_text(str(PRACTICE_QUERIES - 1))
        page.keyboard.press("Backspace")  # an undo gives the practice label back
        expect(page.locator("#counter")).to_have_text(f"0 of {PRACTICE_QUERIES}")
        rater.wait_playing()
        page.keyboard.press("3")
        rater.wait_sent()
        page.reload()  # the server's count, after a reload
        expect(page.locator("#counter")).to_have_text(f"1 of {PRACTICE_QUERIES}")
        rater.wait_playing()
        page.keyboard.press("1")
        expect(page.get_by_role("heading", name="Practice done")).to_be_visible()
        expect(page.locator("#counter")).to_have_text(f"{PRACTICE_QUERIES} of {PRACTICE_QUERIES}")
        page.keyboard.press("Enter")  # = Start: the condition counts labels given, from 0
        expect(page.locator("#counter-label")).to_have_text("Labels given")
        expect(page.locator("#counter")).to_have_text("0")
        rater.ignore_errors("409")  # the API's "practice round is finished"


def test_the_consent_page_shows_the_researchers_text_beside_the_summary(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_segment, real_clip  # type: ignore[no-untyped-def]
) -> None:
    token = make_participant(session_factory, real_segment, real_clip, minutes=1)
    with session_factory() as session:
        session.execute(update(Experiment).values(
            consent_text="Approved by the **Ethics Board** (ERC-117). Pay: £2 for 10 minutes. Contact: study@example.org"
        ))  # fmt: skip
        session.commit()
    with open_page(browser, live_server, token) as rater:
        page = rater.open().page
        expect(page.locator("#consent-summary")).to_contain_text("for 1 minute, with a short questionnaire after it.")
        text = page.locator("#consent-text")
        expect(text).to_be_visible()
        expect(text.locator("strong")).to_have_text("Ethics Board")
        expect(text).to_contain_text("Pay: £2 for 10 minutes")
        summary, own = page.locator("#consent-summary").bounding_box(), text.bounding_box()
        assert summary is not None and own is not None and own["y"] >= summary["y"] + summary["height"]
        page.get_by_label("I have read the above and agree to take part.").check()
        page.get_by_role("button", name="Continue").click()
        expect(page.locator("#study")).to_have_attribute("data-kind", "samples", timeout=TIMEOUT_MS)


def test_the_dashboards_waiting_warning_is_a_notice_shown_only_while_someone_waits(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_segment, real_clip  # type: ignore[no-untyped-def]
) -> None:
    _waiting_pair(session_factory, real_segment, real_clip)
    with session_factory() as session:
        experiment_id = session.query(Experiment.id).scalar()
    set_test_password(session_factory)
    context = browser.new_context(base_url=live_server, viewport=DESKTOP)
    try:
        page = context.new_page()
        page.set_default_timeout(TIMEOUT_MS)
        page.goto("/login")
        page.get_by_label("Username").fill("researcher")
        page.get_by_label("Password").fill(PASSWORD)
        page.keyboard.press("Enter")
        page.wait_for_url(re.compile(r"/$"))
        page.goto(f"/experiments/{experiment_id}/dashboard")
        warning = page.locator("p.capacity-warning")
        # The other participant waits for clips of a run a worker trains: the researcher is told, in a notice.
        expect(warning).to_be_visible()
        expect(warning).to_have_text(re.compile(r"^1 participant waits for clips"))
        style = warning.evaluate("e => { const s = getComputedStyle(e); return [s.borderLeftWidth, s.backgroundColor]; }")
        notice = page.evaluate(
            "() => { const p = document.createElement('p'); p.className = 'notice notice-error'; p.textContent = 'x';"
            " document.body.append(p); const w = getComputedStyle(p).borderLeftWidth; p.remove(); return w; }"
        )
        assert style[0] == notice == "4px" and style[1] != "rgba(0, 0, 0, 0)"  # framed as the other notices, tinted
        with session_factory() as session:  # clips for everyone: nobody waits any more
            for run_id in session.scalars(select(Run.id)):
                add_preference_queries(session, run_id=run_id, segment=real_segment, clip=real_clip, n=1)
        page.reload()
        expect(warning).to_be_hidden()
        assert warning.inner_text() == ""
    finally:
        context.close()
