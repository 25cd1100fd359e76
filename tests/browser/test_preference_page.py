"""The preference condition's page in a real headless Chromium: two clips side by side, in sync,
labelled by keys, buttons and taps, with the next pair preloaded."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from sqlalchemy.orm import Session, sessionmaker

from tests.browser.conftest import (
    DESKTOP,
    PHONE,
    SCREENSHOTS,
    Rater,
    assert_controls_on_screen,
    labels_of,
    open_page,
)
from tests.conftest import Study, add_preference_queries
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData

from playwright.sync_api import Browser, Route, expect  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]

# Both clips' playback positions at one instant, and how far apart they are (modulo a loop).
POSITIONS_JS = """() => {
    const [a, b] = [...document.querySelectorAll('#stage video.is-active')];
    const d = Math.abs(a.currentTime - b.currentTime);
    const duration = Math.min(a.duration, b.duration);
    return {a: a.currentTime, b: b.currentTime, apart: Math.min(d, duration - d),
            playing: !a.paused && !b.paused, ready: [a.readyState, b.readyState],
            width: [a.videoWidth, b.videoWidth]};
}"""


@pytest.fixture
def pair_rater(browser: Browser, live_server: str, preference_study: Study) -> Iterator[Rater]:
    with open_page(browser, live_server, preference_study.token) as result:
        yield result


def test_two_clips_play_side_by_side_in_sync(pair_rater: Rater, preference_study: Study) -> None:
    page = pair_rater.open().page
    assert pair_rater.wait_playing() == preference_study.query_ids[0]
    expect(page.locator("#stage video.is-active")).to_have_count(2)

    samples = []
    for _ in range(6):
        samples.append(page.evaluate(POSITIONS_JS))
        page.wait_for_timeout(170)
    for s in samples:
        assert s["playing"] and min(s["ready"]) >= 3 and min(s["width"]) > 0, s
        assert s["apart"] < 0.2, s  # started together, kept together
    # Both advance (a position repeats only at a loop, never for all samples).
    assert len({round(s["a"], 3) for s in samples}) > 3 and len({round(s["b"], 3) for s in samples}) > 3

    # Same size, square, next to each other, and as large as a rating clip on this screen.
    left, right = (page.locator(f"#stage .screen[data-side='{i}']").bounding_box() for i in range(2))
    assert left and right
    assert left["width"] == pytest.approx(left["height"], abs=1)
    assert (right["width"], right["height"]) == pytest.approx((left["width"], left["height"]), abs=1)
    assert right["y"] == pytest.approx(left["y"], abs=1) and right["x"] > left["x"] + left["width"]
    assert left["height"] >= 0.5 * DESKTOP["height"]
    expect(page.locator(".screen-label").nth(0)).to_have_text("Left", use_inner_text=True)
    expect(page.locator(".screen-label").nth(1)).to_have_text("Right", use_inner_text=True)

    # Each button says its keys.
    for name, keys in [("Left is better", "ArrowLeft A"), ("Right is better", "ArrowRight D"),
                       ("Equally good", "= W"), ("Can’t tell", "Space X")]:
        button = page.get_by_role("button", name=name)
        expect(button).to_have_attribute("aria-keyshortcuts", keys)
        expect(button).to_have_attribute("aria-disabled", "false")
    expect(page.get_by_role("button", name="Left is better").locator("kbd")).to_have_text(["←", "A"])
    assert_controls_on_screen(page, DESKTOP["height"])
    page.screenshot(path=str(SCREENSHOTS / "participant-preference.png"))


def test_keys_and_buttons_store_preferences(
    pair_rater: Rater,
    preference_study: Study,
    session_factory: sessionmaker[Session],
    real_segment: SegmentData,
    real_clip: EncodedClip,
) -> None:
    with session_factory() as session:
        add_preference_queries(session, run_id=preference_study.run_id, segment=real_segment, clip=real_clip, n=3)
    page = pair_rater.open().page
    shown: list[int] = [pair_rater.wait_playing()]

    def next_pair() -> None:
        shown.append(pair_rater.wait_playing(previous=shown[-1]))

    pair_rater.wait_upcoming()
    page.keyboard.press("ArrowRight")
    next_pair()
    expect(page.locator("#stage")).to_have_attribute("data-preloaded", "true")  # the pair was preloaded
    page.keyboard.press("=")
    next_pair()
    page.get_by_role("button", name="Left is better").click()
    next_pair()
    page.keyboard.press(" ")  # Space right after a click: "can't tell", not a second click
    next_pair()
    page.keyboard.press("S")
    next_pair()
    page.keyboard.press("a")
    next_pair()
    page.keyboard.press("d")
    next_pair()
    pair_rater.wait_sent()

    labels = labels_of(session_factory, preference_study.token)
    assert [(x.query_id, x.preference, x.cant_tell, x.skipped, x.rating) for x in labels] == [
        (shown[0], 1.0, False, False, None),
        (shown[1], 0.5, False, False, None),
        (shown[2], 0.0, False, False, None),
        (shown[3], None, True, False, None),
        (shown[4], None, False, True, None),
        (shown[5], 0.0, False, False, None),
        (shown[6], 1.0, False, False, None),
    ]
    assert len(set(shown)) == len(shown)
    # Skips and can't-tells are stored; the counter counts all but skips.
    expect(page.locator("#counter")).to_have_text("6")

    # Backspace undoes the last one, and its pair comes back.
    page.keyboard.press("Backspace")
    pair_rater.wait_query(shown[6])
    pair_rater.wait_sent()
    assert labels_of(session_factory, preference_study.token)[-1].undone_at is not None
    expect(page.locator("#counter")).to_have_text("5")
    page.keyboard.press("w")
    pair_rater.wait_sent()
    last = labels_of(session_factory, preference_study.token)[-1]
    assert (last.query_id, last.preference, last.undone_at) == (shown[6], 0.5, None)


def test_a_focused_button_keeps_enter_and_space(
    pair_rater: Rater, preference_study: Study, session_factory: sessionmaker[Session]
) -> None:
    """Keyboard users who Tab to a button activate it with Enter or Space, as anywhere else."""
    page = pair_rater.open().page
    first = pair_rater.wait_playing()
    pair_rater.wait_upcoming()
    page.get_by_role("button", name="Right is better").focus()
    page.keyboard.press("Enter")
    second = pair_rater.wait_playing(previous=first)
    pair_rater.wait_upcoming()
    page.keyboard.press(" ")  # the same focused button again, not "can't tell"
    pair_rater.wait_playing(previous=second)
    pair_rater.wait_sent()
    labels = labels_of(session_factory, preference_study.token)
    assert [(x.query_id, x.preference, x.cant_tell) for x in labels] == [(first, 1.0, False), (second, 1.0, False)]


def test_cant_tell_is_sent_as_an_explicit_null(pair_rater: Rater, preference_study: Study) -> None:
    page = pair_rater.open().page
    pair_rater.wait_playing()
    bodies: list[str] = []

    def record(route: Route) -> None:
        bodies.append(route.request.post_data or "")
        route.continue_()

    page.route("**/api/participant/*/labels", record)
    page.keyboard.press("x")
    pair_rater.wait_sent()
    assert len(bodies) == 1 and '"preference":null' in bodies[0]


def test_a_pair_can_be_labelled_by_touch_alone_on_a_phone(
    browser: Browser, live_server: str, preference_study: Study, session_factory: sessionmaker[Session]
) -> None:
    with open_page(browser, live_server, preference_study.token, PHONE, is_mobile=True, has_touch=True) as rater:
        page = rater.open().page
        first = rater.wait_playing()
        # Stacked: one clip above the other, each as wide as fits, the buttons still on screen.
        top, bottom = (page.locator(f"#stage .screen[data-side='{i}']").bounding_box() for i in range(2))
        assert top and bottom
        assert bottom["y"] >= top["y"] + top["height"] and bottom["x"] == pytest.approx(top["x"], abs=1)
        assert top["width"] == pytest.approx(top["height"], abs=1) and top["width"] >= 0.5 * PHONE["width"]
        assert_controls_on_screen(page, PHONE["height"])
        page.wait_for_timeout(300)
        page.screenshot(path=str(SCREENSHOTS / "participant-preference-phone.png"))

        page.get_by_role("button", name="Right is better").tap()
        second = rater.wait_playing(previous=first)
        page.get_by_role("button", name="Equally good").tap()
        rater.wait_playing(previous=second)
        rater.wait_sent()
        labels = labels_of(session_factory, preference_study.token)
        assert [(x.query_id, x.preference) for x in labels] == [(first, 1.0), (second, 0.5)]
