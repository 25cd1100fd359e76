"""The rating page's class anchors overlay in a real headless Chromium: `?` opens it over the
clip, it shows each class's examples, no key answers, skips or undoes behind it, and closing it
(`?`, Escape, the Close button) leaves the same clip on screen and the condition's clock going."""

from __future__ import annotations

import re
import time
from datetime import timedelta

import pytest
from playwright.sync_api import Browser, expect  # noqa: E402
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition
from app.models import Experiment, Query, utcnow
from app.raters import anchors
from tests.browser.conftest import labels_of, open_page
from tests.conftest import CLASSES, make_study
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]

ANCHORS_PLAYABLE_JS = """() => [...document.querySelectorAll('#anchors-dialog video')]
    .every((v) => v.readyState >= 2 && v.videoWidth > 0)"""


def countdown_seconds(text: str) -> int:
    minutes, seconds = re.fullmatch(r"(\d+):(\d\d)", text.strip()).groups()  # type: ignore[union-attr]
    return int(minutes) * 60 + int(seconds)


def test_question_mark_shows_the_anchors_and_the_clip_and_clock_stay(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_segment: SegmentData,
    real_clip: EncodedClip,
) -> None:
    study = make_study(
        session_factory, condition=RatingCondition(n_classes=4, class_labels=tuple(CLASSES)), segment=real_segment,
        clip=real_clip, n_queries=3, ends_at=utcnow() + timedelta(minutes=10),
    )  # fmt: skip
    with session_factory() as session:
        experiment = session.get(Experiment, study.experiment_id)
        query = session.get(Query, study.query_ids[0])
        assert experiment is not None and query is not None
        for index, caption in ((0, "falls over"), (3, "runs fast")):
            anchors.add_anchor_from_clip(
                session, experiment=experiment, condition="rating-4", class_index=index, clip_id=query.clip_a_id,
                caption=caption, now=utcnow(),
            )  # fmt: skip

    with open_page(browser, live_server, study.token) as rater:
        page = rater.open().page
        first = rater.wait_playing()
        dialog = page.locator("#anchors-dialog")
        expect(dialog).to_be_hidden()
        expect(page.locator("#countdown")).to_have_text(re.compile(r"^\d+:\d\d$"))
        before = countdown_seconds(page.inner_text("#countdown"))

        page.keyboard.press("?")
        expect(dialog).to_be_visible()
        figures = dialog.locator("figure.anchor")
        expect(figures).to_have_count(2)
        expect(figures.nth(0).locator(".anchor-tag")).to_have_text("This is very bad")
        expect(figures.nth(1).locator(".anchor-tag")).to_have_text("This is very good")
        expect(figures.nth(0)).to_contain_text("falls over")
        page.wait_for_function(ANCHORS_PLAYABLE_JS)  # the examples load and play under the token

        # Behind the overlay nothing is answered, skipped or undone.
        for key in ("1", "4", "s", "Backspace", "ArrowLeft"):
            page.keyboard.press(key)
        time.sleep(1.2)  # the clock goes on meanwhile
        expect(dialog).to_be_visible()
        page.keyboard.press("?")
        expect(dialog).to_be_hidden()
        assert rater.query_id() == first
        rater.wait_query(first)
        assert labels_of(session_factory, study.token) == []
        expect(page.locator("#counter")).to_have_text("0")
        after = countdown_seconds(page.inner_text("#countdown"))
        assert 0 < before - after <= 5 and after > 9 * 60  # the same clock, still running

        # The Examples button opens it too, Escape closes it; then the keys answer again.
        page.click("#anchors-open")
        expect(dialog).to_be_visible()
        page.keyboard.press("Escape")
        expect(dialog).to_be_hidden()
        page.click("#anchors-open")
        page.click("#anchors-close")
        expect(dialog).to_be_hidden()
        assert rater.query_id() == first
        page.keyboard.press("2")
        rater.wait_playing(previous=first)
        rater.wait_sent()
        stored = labels_of(session_factory, study.token)
        assert [(label.query_id, label.rating) for label in stored] == [(first, 1)]
        expect(page.locator("#counter")).to_have_text("1")
