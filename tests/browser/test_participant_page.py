"""The participant's rating page in a real headless Chromium against the real app.

Every page is served with the strict Content-Security-Policy the app will get (no inline
script or style), and any console error or page error fails the test.

The helpers shared by the browser test modules (browser, open_page, Rater, labels_of) are in
tests/browser/conftest.py.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Iterator

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.models import Participant

from tests.browser.conftest import (
    DESKTOP,
    PHONE,
    SCREENSHOTS,
    Rater,
    assert_controls_on_screen,
    labels_of,
    open_page,
)
from tests.conftest import CLASSES, Study, add_rating_queries
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData

from playwright.sync_api import Browser, Route, expect  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]


@pytest.fixture
def rater(browser: Browser, live_server: str, study: Study) -> Iterator[Rater]:
    with open_page(browser, live_server, study.token) as result:
        yield result


def answer_by_api(base_url: str, token: str, n: int) -> None:
    with httpx.Client(base_url=base_url) as http:
        for _ in range(n):
            query = http.get(f"/api/participant/{token}/next").json()
            body = {"id": uuid.uuid4().hex, "query_id": query["query_id"], "rating": 1}
            assert http.post(f"/api/participant/{token}/labels", json=body).status_code == 201


def test_page_plays_the_clip_and_shows_one_button_per_class(rater: Rater, study: Study) -> None:
    page = rater.open().page
    assert rater.wait_playing() == study.query_ids[0]

    buttons = page.locator("#rater button.rate")
    expect(buttons).to_have_count(len(CLASSES))
    for i, label in enumerate(CLASSES):
        button = buttons.nth(i)
        expect(button).to_be_visible()
        expect(button.locator(".rate-label")).to_have_text(label)
        expect(button.locator("kbd")).to_have_text(str(i + 1))
        expect(button).to_have_attribute("aria-keyshortcuts", str(i + 1))
        expect(button).to_have_attribute("aria-disabled", "false")
    expect(page.get_by_role("button", name="Undo")).to_be_visible()
    expect(page.get_by_role("button", name="Skip")).to_be_visible()
    expect(page.get_by_role("status")).to_be_attached()
    expect(page.locator("#counter")).to_have_text("0")
    # The demo's condition is untimed, and not practice: no countdown, no banner.
    expect(page.locator("#countdown")).to_have_count(0)
    expect(page.locator("#practice-banner")).to_have_count(0)

    # Large and centred: the clip fills most of the viewport's height and sits mid-page.
    box = page.locator("#stage").bounding_box()
    assert box is not None and box["width"] == pytest.approx(box["height"], abs=1)
    assert box["height"] >= 0.5 * DESKTOP["height"]
    assert abs(box["x"] + box["width"] / 2 - DESKTOP["width"] / 2) < 2
    assert_controls_on_screen(page, DESKTOP["height"])

    page.wait_for_timeout(300)  # a frame further into the clip
    page.screenshot(path=str(SCREENSHOTS / "participant-rating.png"))


def test_opening_the_page_starts_a_participant_nobody_started(
    browser: Browser, live_server: str, study: Study, session_factory: sessionmaker[Session]
) -> None:
    """The page's script POSTs start (the GET of the page starts nothing), then the first clip plays."""
    with session_factory() as session:
        participant = session.scalars(select(Participant).where(Participant.token == study.token)).one()
        participant.assignments[0].started_at = None  # the link was never opened
        session.commit()
    with open_page(browser, live_server, study.token) as rater:
        starts: list[str] = []
        rater.page.on("request", lambda r: starts.append(r.method) if r.url.endswith("/start") else None)
        rater.open()
        assert rater.wait_playing() == study.query_ids[0]
        assert starts == ["POST"]
    with session_factory() as session:
        participant = session.scalars(select(Participant).where(Participant.token == study.token)).one()
        assert participant.stage_started_at is not None and participant.assignments[0].started_at is not None


def test_rating_page_fits_a_phone(browser: Browser, live_server: str, study: Study) -> None:
    with open_page(browser, live_server, study.token, PHONE, is_mobile=True, has_touch=True) as rater:
        page = rater.open().page
        rater.wait_playing()
        box = page.locator("#stage").bounding_box()
        assert box is not None and box["width"] == pytest.approx(box["height"], abs=1)
        assert box["width"] >= 0.8 * PHONE["width"]
        assert_controls_on_screen(page, PHONE["height"])
        page.tap("#rater button.rate >> nth=1")  # a tap rates too
        rater.wait_playing(previous=study.query_ids[0])
        page.wait_for_timeout(300)
        page.screenshot(path=str(SCREENSHOTS / "participant-rating-phone.png"))


def test_key_rates_the_shown_clip_and_the_next_one_plays(
    rater: Rater, study: Study, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    page.wait_for_timeout(200)  # so the response time is clearly positive

    page.keyboard.press("3")
    second = rater.wait_playing(previous=first)

    assert second != first
    rater.wait_sent()
    (label,) = labels_of(session_factory, study.token)
    assert (label.query_id, label.rating, label.skipped, label.undone_at) == (first, 2, False, None)
    assert label.client_shown_at is not None
    assert label.response_ms is not None and label.response_ms >= 150
    assert 8 <= len(label.client_id) <= 64
    expect(page.locator("#counter")).to_have_text("1")
    expect(page.get_by_role("status")).to_contain_text("good")


def test_the_next_clip_is_preloaded_and_shown_before_the_label_is_sent(
    rater: Rater, study: Study, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    upcoming = rater.wait_upcoming()
    assert upcoming == study.query_ids[1]

    held: list[Route] = []
    page.route("**/api/participant/*/labels", lambda route: held.append(route))
    page.keyboard.press("2")
    # Swapped in at once, from the hidden player that had it loaded, while the POST still waits.
    expect(page.locator("#stage")).to_have_attribute("data-query-id", str(upcoming))
    expect(page.locator("#stage")).to_have_attribute("data-preloaded", "true")
    rater.wait_query(upcoming)
    expect(page.locator("button.rate").first).to_have_attribute("aria-disabled", "false")
    page.wait_for_timeout(200)
    assert len(held) == 1 and json.loads(held[0].request.post_data or "{}")["query_id"] == first
    assert labels_of(session_factory, study.token) == []
    expect(page.locator("#rater")).to_have_attribute("data-pending", "1")

    page.unroute("**/api/participant/*/labels")
    held[0].continue_()
    rater.wait_sent()
    assert [(x.query_id, x.rating) for x in labels_of(session_factory, study.token)] == [(first, 1)]
    # In the background the page learnt the next upcoming query and preloads it.
    assert rater.wait_upcoming() == study.query_ids[2]
    page.keyboard.press("4")
    rater.wait_query(study.query_ids[2])
    expect(page.locator("#stage")).to_have_attribute("data-preloaded", "true")
    rater.wait_sent()
    expect(page.locator("#counter")).to_have_text("2")


def test_backspace_undoes_the_last_label_and_the_clip_comes_back(
    rater: Rater, study: Study, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    page.keyboard.press("3")
    second = rater.wait_playing(previous=first)
    expect(page.locator("#counter")).to_have_text("1")

    deletes: list[str] = []
    page.on("request", lambda r: deletes.append(r.url) if r.method == "DELETE" else None)
    page.keyboard.press("Backspace")
    rater.wait_query(first)
    expect(page.locator("#counter")).to_have_text("0")
    expect(page.get_by_role("status")).to_contain_text("Undone")
    rater.wait_sent()
    (label,) = labels_of(session_factory, study.token)
    assert label.query_id == first and label.undone_at is not None
    assert [url.rsplit("/", 1)[1] for url in deletes] == [label.client_id]  # undone by its id

    # Re-rated, then the clip that was on screen before the undo comes back.
    page.keyboard.press("1")
    rater.wait_query(second)
    rater.wait_sent()
    labels = labels_of(session_factory, study.token)
    assert [(x.query_id, x.rating, x.undone_at is None) for x in labels] == [(first, 2, False), (first, 0, True)]
    expect(page.locator("#counter")).to_have_text("1")


def test_an_undo_lost_on_the_network_is_retried(
    rater: Rater, study: Study, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    page.keyboard.press("2")
    rater.wait_playing(previous=first)
    rater.wait_sent()

    tries: list[str] = []

    def flaky(route: Route) -> None:
        tries.append(route.request.url)
        if len(tries) == 1:
            route.fetch()  # the server undoes it, but the answer never arrives
            route.abort("connectionreset")
        else:
            route.continue_()

    page.route("**/api/participant/*/labels/*", flaky)
    page.keyboard.press("Backspace")
    rater.wait_query(first)
    rater.wait_sent()
    assert len(tries) == 2 and tries[0] == tries[1]
    (label,) = labels_of(session_factory, study.token)
    assert label.undone_at is not None
    expect(page.locator("#counter")).to_have_text("0")
    expect(page.locator("#problem")).to_be_hidden()
    rater.ignore_errors("ERR_CONNECTION_RESET")


def test_mouse_click_rates_and_s_skips(rater: Rater, study: Study, session_factory: sessionmaker[Session]) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    page.get_by_role("button", name="very bad").click()
    second = rater.wait_playing(previous=first)
    page.keyboard.press("s")
    third = rater.wait_playing(previous=second)
    page.get_by_role("button", name="Skip").click()
    fourth = rater.wait_playing(previous=third)

    rater.wait_sent()
    labels = labels_of(session_factory, study.token)
    assert [(x.query_id, x.rating, x.skipped) for x in labels] == [
        (first, 0, False), (second, None, True), (third, None, True)
    ]
    assert len({first, second, third, fourth}) == 4
    expect(page.locator("#counter")).to_have_text("1")  # skips are not counted

    page.get_by_role("button", name="Undo").click()  # the mouse undoes too: the last skip
    rater.wait_query(third)
    rater.wait_sent()
    assert labels_of(session_factory, study.token)[-1].undone_at is not None


def test_empty_queue_says_why_it_waits_and_recovers(
    rater: Rater,
    study: Study,
    live_server: str,
    session_factory: sessionmaker[Session],
    real_segment: SegmentData,
    real_clip: EncodedClip,
) -> None:
    answer_by_api(live_server, study.token, len(study.query_ids) - 1)
    page = rater.open().page
    last = rater.wait_playing()
    assert last == study.query_ids[-1]
    expect(page.locator("#stage")).to_have_attribute("data-upcoming-id", "")

    page.keyboard.press("2")
    # No worker trains the run (none runs in this test): their place in line, and the clock stands still.
    expect(page.get_by_role("status")).to_have_text(
        "Waiting for a trainer to make clips for you: you are number 1 in line (no trainer is running right now)."
        " Your time stands still meanwhile."
    )
    expect(page.locator("#rater")).to_have_attribute("data-state", "waiting")
    expect(page.locator("#stage .stage-overlay")).to_be_visible()
    expect(page.locator("#stage")).to_have_attribute("data-query-id", "")
    for i in range(len(CLASSES)):
        expect(page.locator("button.rate").nth(i)).to_have_attribute("aria-disabled", "true")
    page.keyboard.press("2")  # nothing to rate: ignored
    expect(page.locator("#counter")).to_have_text(str(len(study.query_ids)))

    with session_factory() as session:
        (new,) = add_rating_queries(session, run_id=study.run_id, segment=real_segment, clip=real_clip, n=1)
    rater.wait_query(new)
    expect(page.get_by_role("status")).to_have_text("Rate this clip.")
    assert len(labels_of(session_factory, study.token)) == len(study.query_ids)


def test_keys_while_a_label_is_in_flight_never_answer_a_query_twice(
    rater: Rater, study: Study, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    second = rater.wait_upcoming()
    held: list[Route] = []
    page.route("**/api/participant/*/labels", lambda route: held.append(route))

    # The first key answers the first clip and brings the preloaded second one; the next key
    # answers that. Nothing more is known until the server answers, so the rest is ignored.
    for key in ["3", "3", "1", "s"]:
        page.keyboard.press(key)
    # force: a real click now, without waiting for the button to be enabled again.
    page.get_by_role("button", name="very good").click(force=True)
    expect(page.locator("#rater")).to_have_attribute("data-state", "loading")
    page.wait_for_timeout(300)
    assert len(held) == 1  # sent one at a time, in order
    page.unroute("**/api/participant/*/labels")
    held[0].continue_()

    third = rater.wait_playing(previous=second)
    rater.wait_sent()
    assert [(x.query_id, x.rating) for x in labels_of(session_factory, study.token)] == [(first, 2), (second, 2)]
    assert third not in (first, second)
    expect(page.locator("#counter")).to_have_text("2")


def test_lost_response_and_503_are_retried_with_the_same_id(
    rater: Rater, study: Study, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    bodies: list[dict] = []

    def flaky(route: Route) -> None:
        bodies.append(json.loads(route.request.post_data or "{}"))
        if len(bodies) == 1:
            route.fulfill(status=503, headers={"Retry-After": "0"}, json={"detail": "busy", "code": "database_unavailable"})
        elif len(bodies) == 2:
            route.fetch()  # the server stores it, but the answer never arrives
            route.abort("connectionreset")
        else:
            route.continue_()

    first = rater.wait_playing()
    page.route("**/api/participant/*/labels", flaky)
    page.keyboard.press("4")
    rater.wait_playing(previous=first)
    rater.wait_sent()

    assert len(bodies) == 3 and len({b["id"] for b in bodies}) == 1
    (label,) = labels_of(session_factory, study.token)
    assert (label.query_id, label.rating, label.client_id) == (first, 3, bodies[0]["id"])
    expect(page.locator("#counter")).to_have_text("1")
    expect(page.locator("#problem")).to_be_hidden()
    rater.ignore_errors("503", "ERR_CONNECTION_RESET")


def test_a_label_pending_when_the_page_closes_is_sent_on_the_next_visit(
    rater: Rater, study: Study, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    page.route("**/api/participant/*/labels", lambda route: route.abort("internetdisconnected"))
    page.keyboard.press("2")
    expect(page.locator("#problem")).to_contain_text("your answer is kept")
    rater.wait_playing(previous=first)  # the next clip shows meanwhile
    assert labels_of(session_factory, study.token) == []

    page.unroute("**/api/participant/*/labels")
    page.reload()
    rater.wait_playing(previous=first)
    rater.wait_sent()
    (label,) = labels_of(session_factory, study.token)
    assert (label.query_id, label.rating) == (first, 1)
    expect(page.locator("#counter")).to_have_text("1")
    rater.ignore_errors("ERR_INTERNET_DISCONNECTED")


def test_undo_works_after_a_reload(rater: Rater, study: Study, session_factory: sessionmaker[Session]) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    page.keyboard.press("2")
    rater.wait_playing(previous=first)
    rater.wait_sent()
    page.reload()
    rater.wait_playing(previous=first)
    page.keyboard.press("Backspace")
    rater.wait_query(first)
    rater.wait_sent()
    (label,) = labels_of(session_factory, study.token)
    assert label.undone_at is not None


def test_a_rejected_label_shows_why_and_the_page_moves_on(
    rater: Rater, study: Study, live_server: str, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    answer_by_api(live_server, study.token, 1)  # answers the shown query behind the page's back

    page.keyboard.press("1")
    expect(page.get_by_role("alert")).to_contain_text("not stored")
    expect(page.get_by_role("alert")).to_contain_text("already answered")
    rater.wait_playing(previous=first)
    rater.wait_sent()
    assert [x.rating for x in labels_of(session_factory, study.token)] == [1]
    rater.ignore_errors("409")


def test_the_page_follows_the_server_when_it_shows_another_query(
    rater: Rater, study: Study, live_server: str, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    second = rater.wait_upcoming()
    # Another tab (here: the API) answers the preloaded query behind the page's back.
    with httpx.Client(base_url=live_server) as http:
        body = {"id": uuid.uuid4().hex, "query_id": second, "rating": 3}
        assert http.post(f"/api/participant/{study.token}/labels", json=body).status_code == 201
    # Rating the first clip brings the preloaded second one on screen at once; the server's
    # next answer names a third as current, and the page shows that one.
    page.keyboard.press("1")
    third = rater.wait_playing(previous=second)
    rater.wait_sent()
    assert third not in (first, second)
    labels = labels_of(session_factory, study.token)
    assert sorted((x.query_id, x.rating) for x in labels) == sorted([(second, 3), (first, 0)])
