"""Self-enrolment in a real headless Chromium against the real app: a participant arriving from a
Prolific-style URL goes through the study to the platform's completion URL; the same person
coming back (another device) returns to their own session; a declined consent ends with its
own code; a full study says so."""

from __future__ import annotations

import re
from urllib.parse import urlencode, urlsplit

import pytest
from playwright.sync_api import Browser, Page, Route, expect  # noqa: E402
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition, dump_conditions
from app.enrolment import service as enrolment
from app.models import Experiment, Participant, SampleVideo, utcnow
from tests.browser.conftest import TIMEOUT_MS, labels_of, open_page
from tests.conftest import CLASSES, add_rating_queries

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]

CONDITION_SECONDS = 12
PROLIFIC = {"PROLIFIC_PID": "5f1e2d3c4b5a69788796a5b4", "STUDY_ID": "60aa11bb22cc33dd44ee55ff", "SESSION_ID": "s-1"}
COMPLETE = "https://app.prolific.com/submissions/complete"


def make_study(session_factory: sessionmaker[Session], real_clip, cap: int = 5) -> tuple[int, str]:  # type: ignore[no-untyped-def]
    """Consent, one sample video, one short rating condition, thanks; an open enrolment link."""
    with session_factory() as session:
        experiment = Experiment(
            name="Crowd study", env_id="HalfCheetah-v5", env_kwargs={}, flow="study",
            conditions=dump_conditions([RatingCondition(n_classes=4, class_labels=tuple(CLASSES))]),
            practice_queries=0, condition_minutes=CONDITION_SECONDS / 60, break_minutes=0,
            questionnaire_after_condition="", questionnaire_final="",  # none
            instructions="Rate how well the cheetah runs **forward**.",
        )  # fmt: skip
        session.add(experiment)
        session.flush()
        session.add(SampleVideo(experiment_id=experiment.id, desired=True, caption="Forward.", video=real_clip.video,
                                mime_type=real_clip.mime_type))  # fmt: skip
        session.commit()
        link = enrolment.open_link(
            session, experiment=experiment, now=utcnow(),
            data=enrolment.parse_link({
                "cap": cap, "parameters": "PROLIFIC_PID, STUDY_ID, SESSION_ID",
                "completion_url": enrolment.PROLIFIC_COMPLETION_URL, "completion_code": "C1A2B3C4",
                "declined_code": "NOCONSENT",
            }),
        )  # fmt: skip
        return experiment.id, link.slug


def join_path(slug: str, **params: str) -> str:
    return f"/join/{slug}?{urlencode(params)}"


def participant(session_factory: sessionmaker[Session], external_id: str) -> Participant:
    with session_factory() as session:
        found = session.scalar(select(Participant).where(Participant.external_id == external_id))
        assert found is not None
        return found


def stub_platform(page: Page, seen: list[str]) -> None:
    """Prolific's completion page, answered here (the test machine reaches nothing outside)."""

    def fulfil(route: Route) -> None:
        if not route.request.url.startswith(COMPLETE):  # what the page itself asks for, its icon
            route.fulfill(status=204)
            return
        seen.append(route.request.url)
        # The page names its icon inline: Chromium fetches a page's default /favicon.ico outside
        # Playwright's routing, and that lookup of a name nothing resolves here was logged as an error.
        body = '<!doctype html><title>Prolific</title><link rel="icon" href="data:,"><h1>Submitted</h1>'
        route.fulfill(status=200, content_type="text/html", body=body)

    # The whole host, for the whole context: a request past the stub would be a name Chromium
    # cannot resolve here.
    page.context.route(f"{urlsplit(COMPLETE).scheme}://{urlsplit(COMPLETE).netloc}/**", fulfil)


def consent(page: Page) -> None:
    expect(page.get_by_role("heading", name="Welcome")).to_be_visible()
    page.get_by_label("I have read the above and agree to take part.").check()
    page.get_by_role("button", name="Continue").click()
    expect(page.get_by_role("heading", name="What to look for")).to_be_visible()


def test_from_a_prolific_url_through_the_study_to_the_completion_redirect(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    _, slug = make_study(session_factory, real_clip)
    seen: list[str] = []
    with open_page(browser, live_server, token="") as rater:
        page = rater.page
        stub_platform(page, seen)
        page.goto(join_path(slug, **PROLIFIC))
        me = participant(session_factory, PROLIFIC["PROLIFIC_PID"])
        page.wait_for_url(re.compile(rf"/p/{re.escape(me.token)}$"))
        assert me.url_params == PROLIFIC
        add_rating_queries_for(session_factory, me, real_segment, real_clip)
        consent(page)
        page.get_by_role("button", name="Start").click()
        rater.token = me.token
        shown = rater.wait_playing()
        page.keyboard.press("3")  # "good"
        rater.wait_playing(previous=shown)
        rater.wait_sent()
        expect(page.get_by_role("heading", name="Time is up")).to_be_visible(timeout=CONDITION_SECONDS * 1000 + TIMEOUT_MS)
        page.get_by_role("button", name="Continue").click()
        expect(page.get_by_role("heading", name="Thank you!")).to_be_visible()
        expect(page.locator("#completion-code")).to_have_text("C1A2B3C4")
        page.screenshot(path="/tmp/enrolment-thanks.png", full_page=True)
        # A few seconds later the page goes on to Prolific with the completion code.
        page.wait_for_url(f"{COMPLETE}?cc=C1A2B3C4", timeout=enrolment.REDIRECT_S * 1000 + TIMEOUT_MS)
        expect(page.get_by_role("heading", name="Submitted")).to_be_visible()
    assert seen == [f"{COMPLETE}?cc=C1A2B3C4"]
    assert [label.rating for label in labels_of(session_factory, me.token)] == [2]


def add_rating_queries_for(session_factory, me: Participant, real_segment, real_clip) -> None:  # type: ignore[no-untyped-def]
    """Clips for the run the arrival was given (a trainer would render them)."""
    with session_factory() as session:
        (assignment,) = session.get(Participant, me.id).assignments  # type: ignore[union-attr]
        add_rating_queries(session, run_id=assignment.run_id, segment=real_segment, clip=real_clip, n=4)


def test_the_same_person_again_returns_to_their_session_and_the_full_study_says_so(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_clip
) -> None:
    _, slug = make_study(session_factory, real_clip, cap=1)
    with open_page(browser, live_server, token="") as first:
        first.page.goto(join_path(slug, **PROLIFIC))
        consent(first.page)
        token = participant(session_factory, PROLIFIC["PROLIFIC_PID"]).token
        assert first.page.url.endswith(f"/p/{token}")
    # Another device: a new browser, a new Prolific session, the same person. Back where they were.
    with open_page(browser, live_server, token="") as again:
        again.page.goto(join_path(slug, **{**PROLIFIC, "SESSION_ID": "s-2"}))
        again.page.wait_for_url(re.compile(rf"/p/{re.escape(token)}$"))
        expect(again.page.get_by_role("heading", name="What to look for")).to_be_visible()
    # Someone else: the one place is taken.
    with open_page(browser, live_server, token="") as other:
        response = other.page.goto(join_path(slug, PROLIFIC_PID="another-person"))
        assert response is not None and response.status == 409
        expect(other.page.get_by_role("heading", name="This study is full")).to_be_visible()
        other.page.screenshot(path="/tmp/enrolment-full.png", full_page=True)
        other.ignore_errors("status of 409")  # the page's own status, which Chromium logs
    with session_factory() as session:
        assert session.scalars(select(Participant.external_id)).all() == [PROLIFIC["PROLIFIC_PID"]]


def test_declining_consent_goes_back_with_the_declined_code(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_clip
) -> None:
    _, slug = make_study(session_factory, real_clip)
    seen: list[str] = []
    with open_page(browser, live_server, token="") as rater:
        page = rater.page
        stub_platform(page, seen)
        with page.expect_response(lambda r: r.url.endswith("/start")):  # the page has started them
            page.goto(join_path(slug, **PROLIFIC))
        expect(page.get_by_role("heading", name="Welcome")).to_be_visible()
        page.get_by_role("button", name="I do not want to take part").click()
        expect(page.get_by_role("heading", name="You chose not to take part")).to_be_visible()
        expect(page.locator("#completion-code")).to_have_text("NOCONSENT")
        page.wait_for_url(f"{COMPLETE}?cc=NOCONSENT", timeout=enrolment.REDIRECT_S * 1000 + TIMEOUT_MS)
    assert seen == [f"{COMPLETE}?cc=NOCONSENT"]
    assert participant(session_factory, PROLIFIC["PROLIFIC_PID"]).declined_at is not None
