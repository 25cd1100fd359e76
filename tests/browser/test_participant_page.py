"""The participant's page in a real headless Chromium against the real app.

Every page is served with the strict Content-Security-Policy the app will get (no inline
script or style), and any console error or page error fails the test.
"""

from __future__ import annotations

import json
import shutil
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.models import Label, Participant
from tests.conftest import CLASSES, Study, add_rating_queries
from trainer.render import EncodedClip
from trainer.segments import SegmentData

pytest.importorskip("playwright.sync_api")
from playwright.sync_api import Browser, Page, Route, expect, sync_playwright  # noqa: E402

pytestmark = pytest.mark.slow

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; media-src 'self'; "
    "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)
SCREENSHOT = Path("/tmp/participant.png")
TIMEOUT_MS = 15_000

# True once the visible clip is decoded and moving, and its query is `expected` (when given)
# and not `previous`.
PLAYING_JS = """({previous, expected}) => {
    const stage = document.querySelector('#stage');
    const video = stage && stage.querySelector('video.is-active');
    const id = stage && stage.dataset.queryId;
    return !!video && !!id && id !== previous && (expected === '' || id === expected)
        && video.dataset.queryId === id
        && video.readyState >= 3 && video.videoWidth > 0 && !video.paused && video.currentTime > 0;
}"""


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    if shutil.which(CHROMIUM) is None:
        pytest.skip(f"no Chromium at {CHROMIUM}")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@dataclass
class Rater:
    """One participant's page, with what went wrong in it."""

    page: Page
    base_url: str
    token: str
    errors: list[str] = field(default_factory=list)

    def open(self) -> Rater:
        self.page.goto(f"{self.base_url}/p/{self.token}")
        return self

    def wait_playing(self, previous: int | None = None) -> int:
        """Wait for a clip other than `previous` to play; its query id."""
        self.page.wait_for_function(
            PLAYING_JS, arg={"previous": str(previous or ""), "expected": ""}, timeout=TIMEOUT_MS
        )
        return self.query_id()

    def wait_query(self, query_id: int) -> None:
        """Wait for the clip of this query to play."""
        self.page.wait_for_function(
            PLAYING_JS, arg={"previous": "", "expected": str(query_id)}, timeout=TIMEOUT_MS
        )

    def query_id(self) -> int:
        return int(self.page.get_attribute("#stage", "data-query-id") or 0)

    def counter(self) -> str:
        return self.page.inner_text("#counter")


@pytest.fixture
def rater(browser: Browser, live_server: str, study: Study) -> Iterator[Rater]:
    context = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=live_server)
    page = context.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    result = Rater(page, live_server, study.token)

    def with_csp(route: Route) -> None:
        response = route.fetch()
        route.fulfill(response=response, headers={**response.headers, "content-security-policy": CSP})

    page.route("**/p/*", with_csp)
    page.on("console", lambda m: result.errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: result.errors.append(str(e)))
    yield result
    page.unroute_all(behavior="ignoreErrors")
    context.close()
    assert result.errors == []


def labels_of(session_factory: sessionmaker[Session], token: str) -> list[Label]:
    with session_factory() as session:
        return list(
            session.scalars(
                select(Label).join(Participant, Participant.id == Label.participant_id)
                .where(Participant.token == token).order_by(Label.id)
            )
        )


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

    # Large and centred: the clip fills most of the viewport's height and sits mid-page.
    box = page.locator("#stage").bounding_box()
    assert box is not None and box["width"] == pytest.approx(box["height"], abs=1)
    assert box["height"] >= 0.5 * 800
    assert abs(box["x"] + box["width"] / 2 - 640) < 2
    # Every button is on screen without scrolling.
    for locator in [buttons.nth(i) for i in range(len(CLASSES))] + [page.locator("#undo"), page.locator("#skip")]:
        b = locator.bounding_box()
        assert b is not None and b["y"] + b["height"] <= 800 and b["height"] >= 44

    page.wait_for_timeout(300)  # a frame further into the clip
    page.screenshot(path=str(SCREENSHOT))


def test_key_rates_the_shown_clip_and_the_next_one_plays(
    rater: Rater, study: Study, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    page.wait_for_timeout(200)  # so the response time is clearly positive

    page.keyboard.press("3")
    second = rater.wait_playing(previous=first)

    assert second != first
    (label,) = labels_of(session_factory, study.token)
    assert (label.query_id, label.rating, label.skipped, label.undone_at) == (first, 2, False, None)
    assert label.client_shown_at is not None
    assert label.response_ms is not None and label.response_ms >= 150
    assert 8 <= len(label.client_id) <= 64
    expect(page.locator("#counter")).to_have_text("1")
    expect(page.get_by_role("status")).to_contain_text("good")


def test_backspace_undoes_the_last_label_and_the_clip_comes_back(
    rater: Rater, study: Study, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    page.keyboard.press("3")
    second = rater.wait_playing(previous=first)
    expect(page.locator("#counter")).to_have_text("1")

    page.keyboard.press("Backspace")
    rater.wait_query(first)
    (label,) = labels_of(session_factory, study.token)
    assert label.query_id == first and label.undone_at is not None
    expect(page.locator("#counter")).to_have_text("0")
    expect(page.get_by_role("status")).to_contain_text("Undone")

    # Re-rated, then the clip that was on screen before the undo comes back.
    page.keyboard.press("1")
    rater.wait_query(second)
    labels = labels_of(session_factory, study.token)
    assert [(x.query_id, x.rating, x.undone_at is None) for x in labels] == [(first, 2, False), (first, 0, True)]
    expect(page.locator("#counter")).to_have_text("1")


def test_mouse_click_rates_and_s_skips(rater: Rater, study: Study, session_factory: sessionmaker[Session]) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    page.get_by_role("button", name="very bad").click()
    second = rater.wait_playing(previous=first)
    page.keyboard.press("s")
    third = rater.wait_playing(previous=second)
    page.get_by_role("button", name="Skip").click()
    fourth = rater.wait_playing(previous=third)

    labels = labels_of(session_factory, study.token)
    assert [(x.query_id, x.rating, x.skipped) for x in labels] == [
        (first, 0, False), (second, None, True), (third, None, True)
    ]
    assert len({first, second, third, fourth}) == 4
    expect(page.locator("#counter")).to_have_text("1")  # skips are not counted

    page.get_by_role("button", name="Undo").click()  # the mouse undoes too: the last skip
    rater.wait_query(third)
    assert labels_of(session_factory, study.token)[-1].undone_at is not None


def test_empty_queue_says_preparing_and_recovers(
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

    page.keyboard.press("2")
    expect(page.get_by_role("status")).to_have_text("Preparing the next clip…")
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


def test_keys_while_a_label_is_in_flight_do_not_submit_twice(
    rater: Rater, study: Study, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page

    def slow(route: Route) -> None:
        page.wait_for_timeout(600)
        route.continue_()

    first = rater.wait_playing()
    page.route("**/api/participant/*/labels", slow)
    for key in ["3", "3", "1", "s"]:
        page.keyboard.press(key)
    # force: a real click now, without waiting for the button to be enabled again.
    page.get_by_role("button", name="very good").click(force=True)
    second = rater.wait_playing(previous=first)
    page.unroute("**/api/participant/*/labels")
    page.wait_for_timeout(300)
    assert [(x.query_id, x.rating) for x in labels_of(session_factory, study.token)] == [(first, 2)]
    assert rater.query_id() == second


def test_lost_response_and_503_are_retried_with_the_same_id(
    rater: Rater, study: Study, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    bodies: list[dict] = []

    def flaky(route: Route) -> None:
        bodies.append(json.loads(route.request.post_data or "{}"))
        if len(bodies) == 1:
            route.fulfill(status=503, headers={"Retry-After": "0"}, json={"detail": "busy"})
        elif len(bodies) == 2:
            route.fetch()  # the server stores it, but the answer never arrives
            route.abort("connectionreset")
        else:
            route.continue_()

    first = rater.wait_playing()
    page.route("**/api/participant/*/labels", flaky)
    page.keyboard.press("4")
    rater.wait_playing(previous=first)

    assert len(bodies) == 3 and len({b["id"] for b in bodies}) == 1
    (label,) = labels_of(session_factory, study.token)
    assert (label.query_id, label.rating, label.client_id) == (first, 3, bodies[0]["id"])
    expect(page.locator("#counter")).to_have_text("1")
    expect(page.locator("#problem")).to_be_hidden()
    rater.errors[:] = [e for e in rater.errors if "503" not in e and "ERR_CONNECTION_RESET" not in e]


def test_a_label_pending_when_the_page_closes_is_sent_on_the_next_visit(
    rater: Rater, study: Study, session_factory: sessionmaker[Session]
) -> None:
    page = rater.open().page
    first = rater.wait_playing()
    page.route("**/api/participant/*/labels", lambda route: route.abort("internetdisconnected"))
    page.keyboard.press("2")
    expect(page.locator("#problem")).to_contain_text("your answer is kept")
    assert labels_of(session_factory, study.token) == []

    page.unroute("**/api/participant/*/labels")
    page.reload()
    rater.wait_playing(previous=first)
    (label,) = labels_of(session_factory, study.token)
    assert (label.query_id, label.rating) == (first, 1)
    expect(page.locator("#counter")).to_have_text("1")
    rater.errors[:] = [e for e in rater.errors if "ERR_INTERNET_DISCONNECTED" not in e]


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
    assert [x.rating for x in labels_of(session_factory, study.token)] == [1]
    rater.errors[:] = [e for e in rater.errors if "409" not in e]
