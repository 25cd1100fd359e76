"""Nobody stranded, in a real headless Chromium: a self-enrolled participant waiting for clips is
turned away when the researcher lowers the link's longest wait, and their page goes at once to
"the study is full" with its code, then on to the platform's completion URL."""

from __future__ import annotations

import pytest
from playwright.sync_api import Browser, expect
from sqlalchemy import update
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition, dump_conditions
from app.enrolment import service as enrolment
from app.models import EnrolmentLink, Experiment, utcnow
from tests.browser.conftest import TIMEOUT_MS, open_page
from tests.browser.test_enrolment_pages import COMPLETE, PROLIFIC, consent, join_path, participant, stub_platform
from tests.conftest import CLASSES

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]


def make_study(session_factory: sessionmaker[Session], flow: str) -> tuple[int, str]:
    """One rating condition (after consent, samples and practice in the study flow), no clips
    anywhere, and an open enrolment link with a full code."""
    with session_factory() as session:
        experiment = Experiment(
            name="Crowd study", env_id="HalfCheetah-v5", env_kwargs={}, flow=flow,
            conditions=dump_conditions([RatingCondition(n_classes=4, class_labels=tuple(CLASSES))]),
            practice_queries=2, condition_minutes=5, break_minutes=0,
            questionnaire_after_condition="", questionnaire_final="",
        )  # fmt: skip
        session.add(experiment)
        session.commit()
        codes = {"full_code": "FULL42"} if flow == "open" else {"completion_code": "DONE", "full_code": "FULL42"}
        link = enrolment.open_link(
            session, experiment=experiment, now=utcnow(),
            data=enrolment.parse_link({"cap": 5, "parameters": "PROLIFIC_PID, STUDY_ID, SESSION_ID",
                                       "completion_url": enrolment.PROLIFIC_COMPLETION_URL, **codes}),
        )  # fmt: skip
        return experiment.id, link.slug


@pytest.mark.parametrize("flow", ["open", "study"])
def test_a_waiting_participant_turned_away_sees_the_full_code_and_goes_back(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], flow: str
) -> None:
    experiment_id, slug = make_study(session_factory, flow)
    seen: list[str] = []
    with open_page(browser, live_server, token="") as rater:
        page = rater.page
        stub_platform(page, seen)
        page.goto(join_path(slug, **PROLIFIC))
        if flow == "study":  # waiting in practice
            consent(page)
            page.get_by_role("button", name="Start").click()
        expect(page.locator("#rater")).to_have_attribute("data-state", "waiting")
        assert participant(session_factory, PROLIFIC["PROLIFIC_PID"]).turned_away_at is None
        with session_factory() as session:  # the researcher lowers the longest wait
            session.execute(update(EnrolmentLink).where(EnrolmentLink.experiment_id == experiment_id)
                            .values(max_wait_minutes=0.001))  # fmt: skip
            session.commit()
        expect(page.get_by_role("heading", name="The study is full right now")).to_be_visible()
        expect(page.locator("#completion-code")).to_have_text("FULL42")
        page.wait_for_url(f"{COMPLETE}?cc=FULL42", timeout=enrolment.REDIRECT_S * 1000 + TIMEOUT_MS)
        expect(page.get_by_role("heading", name="Submitted")).to_be_visible()
        rater.ignore_errors("status of 409")  # the poll that found them turned away: left_study
    assert seen == [f"{COMPLETE}?cc=FULL42"]
    assert participant(session_factory, PROLIFIC["PROLIFIC_PID"]).turned_away_at is not None
