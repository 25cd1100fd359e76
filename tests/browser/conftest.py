"""What the browser tests share: a real headless Chromium (Debian's, driven by Python playwright),
a page per participant served with the strict Content-Security-Policy the app will get (no
inline script or style), and a check that no console error or page error happened in it.

Rater and its wait_* helpers are for the labelling page; the study's other pages use open_page
and the error check alone.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.models import Label, Participant

from playwright.sync_api import Browser, Page, Route, expect, sync_playwright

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
SCREENSHOTS = Path("/tmp")
TIMEOUT_MS = 15_000
DESKTOP = {"width": 1280, "height": 800}
PHONE = {"width": 390, "height": 844}

# True once every visible clip is decoded and moving, and the query is `expected` (when given)
# and not `previous`.
PLAYING_JS = """({previous, expected}) => {
    const stage = document.querySelector('#stage');
    const videos = stage ? [...stage.querySelectorAll('video.is-active')] : [];
    const id = stage && stage.dataset.queryId;
    return videos.length > 0 && !!id && id !== previous && (expected === '' || id === expected)
        && videos.every((v) => v.dataset.queryId === id && v.readyState >= 3 && v.videoWidth > 0
                               && !v.paused && v.currentTime > 0);
}"""

# The hidden players holding the upcoming query, and whether each can play already.
UPCOMING_JS = """() => {
    const stage = document.querySelector('#stage');
    const id = stage.dataset.upcomingId;
    const videos = [...stage.querySelectorAll('video.clip')]
        .filter((v) => id && v.dataset.queryId === id && !v.classList.contains('is-active'));
    return {id, ready: videos.map((v) => v.readyState >= 3 && !v.error)};
}"""


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    if shutil.which(CHROMIUM) is None:
        pytest.fail(f"no Chromium at {CHROMIUM}: `make test` installs Debian's chromium")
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
        """Wait for the clip(s) of this query to play."""
        self.page.wait_for_function(
            PLAYING_JS, arg={"previous": "", "expected": str(query_id)}, timeout=TIMEOUT_MS
        )

    def wait_upcoming(self) -> int:
        """Wait until the upcoming query is loaded in the hidden players; its query id."""
        self.page.wait_for_function(
            f"() => {{ const u = ({UPCOMING_JS})(); return !!u.id && u.ready.length > 0 && u.ready.every(Boolean); }}",
            timeout=TIMEOUT_MS,
        )
        return int(self.page.get_attribute("#stage", "data-upcoming-id") or 0)

    def wait_sent(self) -> None:
        """Wait until the page has nothing left to send (every label and undo has an answer)."""
        expect(self.page.locator("#rater")).to_have_attribute("data-pending", "0", timeout=TIMEOUT_MS)

    def query_id(self) -> int:
        return int(self.page.get_attribute("#stage", "data-query-id") or 0)

    def counter(self) -> str:
        return self.page.inner_text("#counter")

    def ignore_errors(self, *fragments: str) -> None:
        self.errors[:] = [e for e in self.errors if not any(f in e for f in fragments)]


@contextmanager
def open_page(browser: Browser, base_url: str, token: str, viewport: dict | None = None, **options) -> Iterator[Rater]:
    """A fresh browser context for one participant, with the CSP and error checks."""
    context = browser.new_context(viewport=viewport or DESKTOP, base_url=base_url, **options)
    page = context.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    result = Rater(page, base_url, token)

    def with_csp(route: Route) -> None:
        response = route.fetch()
        route.fulfill(response=response, headers={**response.headers, "content-security-policy": CSP})

    page.route("**/p/*", with_csp)
    page.on("console", lambda m: result.errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: result.errors.append(str(e)))
    # Chromium's console names no URL for a failed load: these say which request it was.
    failed: list[str] = []
    page.on("response", lambda r: failed.append(f"{r.status} {r.request.method} {r.url}") if r.status >= 400 else None)
    try:
        yield result
    finally:
        page.unroute_all(behavior="ignoreErrors")
        context.close()
    assert result.errors == [], f"responses of 400 or more: {failed}"


def labels_of(session_factory: sessionmaker[Session], token: str) -> list[Label]:
    with session_factory() as session:
        return list(
            session.scalars(
                select(Label).join(Participant, Participant.id == Label.participant_id)
                .where(Participant.token == token).order_by(Label.id)
            )
        )


def assert_controls_on_screen(page: Page, height: int) -> None:
    """Every answer button, Undo and Skip are on screen without scrolling, and large enough to tap."""
    buttons = page.locator("#rater button.answer, #undo, #skip")
    for i in range(buttons.count()):
        b = buttons.nth(i).bounding_box()
        assert b is not None and b["y"] >= 0 and b["y"] + b["height"] <= height and b["height"] >= 44, b
