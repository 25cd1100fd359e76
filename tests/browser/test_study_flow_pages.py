"""The study's pages around the labelling (consent, sample videos, questionnaires, the break,
thanks) in a real headless Chromium against the real app, under the strict CSP: a participant
clicks through them, the database follows each step, and every page is photographed on a
desktop and a phone, in light and dark mode (/tmp/study-*.png)."""

from __future__ import annotations

import json
import re

import httpx
import pytest
from playwright.sync_api import Browser, Page, Route, expect  # noqa: E402
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.experiments.records import create_participant
from app.models import Assignment, Experiment, Participant, QuestionnaireResponse, SampleVideo
from tests.app.participants.test_flow import NASA_TLX, shift_clock
from tests.browser.conftest import DESKTOP, PHONE, SCREENSHOTS, open_page
from tests.conftest import CLASSES, assign_conditions

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]

# Two conditions, no practice round, a NASA-TLX after each, a break between, a final comparison.
STAGES = ["consent", "samples", "condition", "questionnaire", "break", "condition", "questionnaire",
          "questionnaire", "thanks"]
CONSENT, SAMPLES, CONDITION_1, TLX_1, BREAK, CONDITION_2, TLX_2, COMPARISON, THANKS = range(len(STAGES))
CONDITION_MINUTES, BREAK_MINUTES = 30, 5
TLX_PROMPTS = {
    "mental_demand": "How mentally demanding was the task?",
    "physical_demand": "How physically demanding was the task?",
    "temporal_demand": "How hurried or rushed was the pace of the task?",
    "performance": "How successful were you in accomplishing what you were asked to do?",
    "effort": "How hard did you have to work to accomplish your level of performance?",
    "frustration": "How insecure, discouraged, irritated, stressed and annoyed were you?",
}
COMPARISON_ANSWERS = {
    "more_demanding": "preference", "more_difficult": "preference", "more_insecure": "no difference",
    "more_discouraged": "rating", "more_successful": "rating", "preferred": "rating",
}
SAMPLES_SHOWN = [
    (True, "It runs forward smoothly, without falling over."),
    (True, ""),
    (False, "It flips onto its back and wriggles."),
]
VARIANTS = [
    ("desktop", "light", DESKTOP, {}),
    ("desktop", "dark", DESKTOP, {}),
    ("phone", "light", PHONE, {"is_mobile": True, "has_touch": True}),
    ("phone", "dark", PHONE, {"is_mobile": True, "has_touch": True}),
]
REM = 16

# Every sample video decoded, and moving where it is on screen (a phone's Chrome pauses muted
# videos out of view).
SAMPLES_PLAYING_JS = """() => {
    const videos = [...document.querySelectorAll('.sample video')];
    const onScreen = (v) => v.getBoundingClientRect().top < window.innerHeight;
    return videos.length > 0 && videos.every((v) => v.readyState >= 2 && v.videoWidth > 0)
        && videos.filter(onScreen).every((v) => !v.paused && v.currentTime > 0);
}"""


def make_participant(session_factory: sessionmaker[Session], real_segment, real_clip) -> str:
    conditions = [RatingCondition(n_classes=4, class_labels=tuple(CLASSES)), PreferenceCondition()]
    with session_factory() as session:
        experiment = Experiment(
            name="Cheetah study", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions(conditions),
            flow="study", practice_queries=0, condition_minutes=CONDITION_MINUTES, break_minutes=BREAK_MINUTES,
            questionnaire_after_condition="nasa-tlx", questionnaire_final="comparison",
            instructions=(
                "The robot is a **half cheetah**. It should run *forward* as fast as it can.\n\n"
                "- Forward and fast is good.\n- Falling over, standing still or running backwards is bad."
            ),
        )
        session.add(experiment)
        session.flush()
        for desired, caption in SAMPLES_SHOWN:
            session.add(SampleVideo(experiment_id=experiment.id, desired=desired, caption=caption,
                                    video=real_clip.video, mime_type=real_clip.mime_type))
        participant = create_participant(session, experiment=experiment)
        assign_conditions(session, experiment=experiment, participant=participant, conditions=conditions,
                          segment=real_segment, clip=real_clip, n_queries=4)
        session.commit()
        return participant.token


def stage_index(session_factory: sessionmaker[Session], token: str) -> int:
    with session_factory() as session:
        return session.scalars(select(Participant.stage_index).where(Participant.token == token)).one()


def responses(session_factory: sessionmaker[Session], token: str) -> list[QuestionnaireResponse]:
    with session_factory() as session:
        return list(
            session.scalars(
                select(QuestionnaireResponse).join(Participant, Participant.id == QuestionnaireResponse.participant_id)
                .where(Participant.token == token).order_by(QuestionnaireResponse.id)
            )
        )


def assignment_ids(session_factory: sessionmaker[Session], token: str) -> list[int]:
    with session_factory() as session:
        return list(
            session.scalars(
                select(Assignment.id).join(Participant, Participant.id == Assignment.participant_id)
                .where(Participant.token == token).order_by(Assignment.position)
            )
        )


def go_to(base_url: str, session_factory: sessionmaker[Session], token: str, target: int) -> None:
    """Through the study by the API (and the clock) up to stage `target`."""
    with httpx.Client(base_url=base_url) as http:
        api = f"/api/participant/{token}"
        assert http.get(f"/p/{token}").status_code == 200
        while (index := http.get(f"{api}/stage").json()["index"]) < target:
            kind = STAGES[index]
            if kind == "consent":
                r = http.post(f"{api}/consent", json={"from_stage": index, "consent": True})
            elif kind == "questionnaire":
                answers = COMPARISON_ANSWERS if index == COMPARISON else NASA_TLX
                r = http.post(f"{api}/questionnaire", json={"from_stage": index, "answers": answers})
            else:
                if kind in ("condition", "break"):
                    shift_clock(session_factory, token, CONDITION_MINUTES + 1 if kind == "condition" else BREAK_MINUTES)
                r = http.post(f"{api}/advance", json={"from_stage": index})
            assert r.status_code == 200 and r.json()["index"] == index + 1, r.text


def tlx_radio(page: Page, item: str, value: int):  # type: ignore[no-untyped-def]
    return page.locator(f'#questionnaire-form input[name="{item}"][value="{value}"]')


def posts_to(page: Page, token: str, path: str) -> list[dict]:
    """The JSON bodies the page POSTs to this participant's API `path` from now on."""
    bodies: list[dict] = []
    url = f"/api/participant/{token}{path}"
    page.on("request", lambda r: bodies.append(json.loads(r.post_data or "{}"))
            if r.method == "POST" and r.url.endswith(url) else None)
    return bodies


def test_consent_samples_condition_questionnaire_break_in_the_browser(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    token = make_participant(session_factory, real_segment, real_clip)
    first, second = assignment_ids(session_factory, token)
    with open_page(browser, live_server, token) as rater:
        page = rater.open().page
        progress = page.locator(".study-progress")

        # Consent: the box must be ticked; a lost answer and a 503 are retried.
        expect(page.get_by_role("heading", name="Welcome")).to_be_visible()
        expect(progress).to_have_text(re.compile(rf"^\s*Step 1 of {len(STAGES)}\s*$"))
        expect(page.locator(".instructions strong")).to_have_text("half cheetah")
        consent_posts = posts_to(page, token, "/consent")
        page.get_by_role("button", name="Continue").click()
        page.wait_for_timeout(300)
        assert consent_posts == [] and stage_index(session_factory, token) == CONSENT
        assert page.eval_on_selector("input[name=consent]", "(box) => box.validity.valueMissing")

        tries: list[str] = []

        def flaky(route: Route) -> None:
            tries.append(route.request.post_data or "")
            if len(tries) == 1:
                route.abort("connectionreset")
            elif len(tries) == 2:
                route.fulfill(status=503, headers={"Retry-After": "0"}, json={"detail": "busy", "code": "database_unavailable"})
            else:
                route.continue_()

        page.route("**/api/participant/*/consent", flaky)
        page.get_by_label("I have read the above and agree to take part.").check()
        page.get_by_role("button", name="Continue").click()
        expect(page.get_by_role("heading", name="What to look for")).to_be_visible()
        assert len(tries) == 3 and all(json.loads(t) == {"from_stage": CONSENT, "consent": True} for t in tries)
        assert stage_index(session_factory, token) == SAMPLES
        page.unroute("**/api/participant/*/consent")

        # Samples: desired first, each with its caption in words; Enter = Start.
        expect(progress).to_contain_text(f"Step 2 of {len(STAGES)}")
        figures = page.locator(".sample")
        expect(figures).to_have_count(len(SAMPLES_SHOWN))
        for i, (desired, caption) in enumerate(SAMPLES_SHOWN):
            tag = r"^\W*Desired$" if desired else r"^\W*Undesired$"
            expect(figures.nth(i).locator(".sample-tag")).to_have_text(re.compile(tag))
            expect(figures.nth(i)).to_have_class(re.compile(r"\bdesired\b" if desired else r"\bundesired\b"))
            if caption:
                expect(figures.nth(i).locator(".sample-caption")).to_have_text(caption)
        page.wait_for_function(SAMPLES_PLAYING_JS)
        page.keyboard.press("Enter")

        # Condition 1 (labelling), then its time runs out on the server's clock.
        rater.wait_playing()
        assert stage_index(session_factory, token) == CONDITION_1
        shift_clock(session_factory, token, CONDITION_MINUTES + 1)
        page.reload()
        expect(page.get_by_role("heading", name="Time is up")).to_be_visible()
        page.get_by_role("button", name="Continue").click()

        # The NASA-TLX: one item left out is named, focused and nothing is stored.
        expect(page.get_by_role("heading", name="How was that task?")).to_be_visible()
        expect(progress).to_contain_text(f"Step {TLX_1 + 1} of {len(STAGES)}")
        assert stage_index(session_factory, token) == TLX_1
        answers = {"mental_demand": 14, "physical_demand": 2, "temporal_demand": 9, "performance": 6,
                   "effort": 13, "frustration": 4}
        for item, value in answers.items():
            points = page.locator(f'#item-{item} input[type="radio"]')
            expect(points).to_have_count(21)
            if item != "effort":
                tlx_radio(page, item, value).click()
                expect(tlx_radio(page, item, value)).to_be_checked()
        tlx_radio(page, "mental_demand", 15).click()  # a change of mind
        answers["mental_demand"] = 15
        questionnaire_posts = posts_to(page, token, "/questionnaire")
        page.get_by_role("button", name="Submit").click()
        problem = page.get_by_role("alert")
        expect(problem).to_be_visible()
        expect(problem).to_contain_text(TLX_PROMPTS["effort"])
        expect(problem).to_contain_text("question 5.")
        for other in TLX_PROMPTS.keys() - {"effort"}:
            expect(problem).not_to_contain_text(TLX_PROMPTS[other])
        effort = page.locator("#item-effort")
        expect(effort).to_have_class(re.compile(r"\bis-missing\b"))
        expect(effort.locator(".item-error")).to_have_text("Please choose an answer.")
        expect(page.locator("#item-mental_demand .item-error")).to_be_hidden()
        expect(tlx_radio(page, "effort", 1)).to_be_focused()
        page.wait_for_timeout(300)
        assert questionnaire_posts == []
        assert responses(session_factory, token) == [] and stage_index(session_factory, token) == TLX_1

        # Answering it clears the mark and the message; the keyboard picks the point.
        page.keyboard.press("ArrowRight")  # from the focused first point to 2 (and checks it)
        expect(tlx_radio(page, "effort", 2)).to_be_checked()
        expect(effort).not_to_have_class(re.compile(r"\bis-missing\b"))
        expect(problem).to_be_hidden()
        tlx_radio(page, "effort", answers["effort"]).click()
        page.get_by_role("button", name="Submit").click()

        # The break: a countdown by the server's clock, Continue only when it is over.
        expect(page.get_by_role("heading", name="Take a break")).to_be_visible()
        assert questionnaire_posts == [{"from_stage": TLX_1, "answers": answers}]
        (response,) = responses(session_factory, token)
        assert (response.questionnaire, response.stage_index, response.assignment_id) == ("nasa-tlx", TLX_1, first)
        assert response.answers == answers
        assert stage_index(session_factory, token) == BREAK
        countdown = page.locator("#countdown")
        expect(countdown).to_have_text(re.compile(rf"^({BREAK_MINUTES - 1}:5\d|{BREAK_MINUTES}:00)$"))
        font_px = float(countdown.evaluate("(el) => parseFloat(getComputedStyle(el).fontSize)"))
        assert font_px >= 3.5 * REM
        proceed = page.get_by_role("button", name="Continue")
        expect(proceed).to_be_disabled()
        page.keyboard.press("Enter")
        page.wait_for_timeout(300)
        assert stage_index(session_factory, token) == BREAK

        # The break ends on the server; the page learns it when it is shown again.
        shift_clock(session_factory, token, BREAK_MINUTES)
        page.evaluate("document.dispatchEvent(new Event('visibilitychange'))")
        expect(countdown).to_have_text("0:00")
        expect(proceed).to_be_enabled()
        expect(page.get_by_role("status")).to_have_text("The break is over. Continue when you are ready.")
        page.keyboard.press("Enter")  # = Continue
        rater.wait_playing()
        assert stage_index(session_factory, token) == CONDITION_2
        assert len(responses(session_factory, token)) == 1
        with session_factory() as session:
            assert session.get(Assignment, second).started_at is not None
        # The consent's lost answer and 503, and the labelling page's "time is up".
        rater.ignore_errors("ERR_CONNECTION_RESET", "503", "409")


def test_the_comparison_questionnaire_and_the_server_checks(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    token = make_participant(session_factory, real_segment, real_clip)
    go_to(live_server, session_factory, token, COMPARISON)
    with open_page(browser, live_server, token, PHONE, is_mobile=True, has_touch=True) as rater:
        page = rater.open().page
        expect(page.get_by_role("heading", name="Comparing the two tasks")).to_be_visible()
        # The conditions by what the participant saw, in their order, and the fixed option.
        demanding = page.locator("#item-more_demanding .choice")
        expect(demanding).to_have_count(3)
        expect(demanding.nth(0)).to_contain_text("Rating one clip at a time")
        expect(demanding.nth(0)).to_contain_text("the first task")
        expect(demanding.nth(1)).to_contain_text("Comparing two clips")
        expect(demanding.nth(1)).to_contain_text("the second task")
        expect(demanding.nth(2)).to_have_text("No difference")
        for row in demanding.all():
            box = row.bounding_box()
            assert box is not None and box["height"] >= 44 and box["width"] >= 0.8 * PHONE["width"]

        # Tap the rows (their labels); "preferred" is left out first.
        for item, value in COMPARISON_ANSWERS.items():
            if item != "preferred":
                page.locator(f'#item-{item} input[value="{value}"]').locator("xpath=..").tap()
                expect(page.locator(f'#item-{item} input[value="{value}"]')).to_be_checked()
        page.get_by_role("button", name="Submit").tap()
        expect(page.get_by_role("alert")).to_contain_text("Which task did you prefer?")
        expect(page.locator('#item-preferred input[value="rating"]')).to_be_focused()
        expect(page.locator("#item-why")).not_to_have_class(re.compile(r"\bis-missing\b"))  # optional
        assert stage_index(session_factory, token) == COMPARISON

        # What the server refuses is marked the same way (here it pretends an answer is unknown).
        page.locator('#item-preferred input[value="rating"]').locator("xpath=..").tap()
        page.locator("#item-why textarea").fill("Quicker to decide.")
        page.route(
            "**/api/participant/*/questionnaire",
            lambda route: route.fulfill(status=422, json={
                "detail": "more_difficult: choose one of the options", "code": "invalid_answers",
                "fields": {"more_difficult": {"code": "answer_invalid", "message": "choose one of the options"}},
            }),
        )
        page.get_by_role("button", name="Submit").tap()
        expect(page.get_by_role("alert")).to_contain_text("Which task was more difficult?")
        expect(page.locator("#item-more_difficult .item-error")).to_have_text(
            "Please check this answer: choose one of the options."
        )
        expect(page.locator('#item-more_difficult input[value="preference"]')).to_be_focused()
        assert responses(session_factory, token)[-1].questionnaire == "nasa-tlx"
        page.unroute("**/api/participant/*/questionnaire")
        rater.ignore_errors("422")

        page.get_by_role("button", name="Submit").tap()
        expect(page.get_by_role("heading", name="Thank you!")).to_be_visible()
        expect(page.locator(".study-progress")).to_contain_text(f"Step {len(STAGES)} of {len(STAGES)}")
        final = responses(session_factory, token)[-1]
        assert (final.questionnaire, final.stage_index, final.assignment_id) == ("comparison", COMPARISON, None)
        assert final.answers == {**COMPARISON_ANSWERS, "why": "Quicker to decide."}
        assert [r.questionnaire for r in responses(session_factory, token)] == ["nasa-tlx", "nasa-tlx", "comparison"]
        assert stage_index(session_factory, token) == THANKS


def check_layout(page: Page, device: str, viewport: dict) -> None:
    """A centred column of at most 42rem, nothing wider than the screen, large buttons."""
    width = viewport["width"]
    assert page.evaluate("document.documentElement.scrollWidth") <= width
    column = page.locator("#study").bounding_box()
    assert column is not None and column["width"] <= 42 * REM + 1
    assert abs(column["x"] + column["width"] / 2 - width / 2) <= 1
    if device == "phone":
        assert column["width"] >= width - 2 * REM
    for button in page.locator("#study button").all():
        box = button.bounding_box()
        assert box is not None and box["height"] >= 48, box


def check_likert(page: Page, device: str) -> None:
    """Each of the 21 points is a visible radio with its number, big enough to tap on a phone,
    in one row on a desktop and in rows of seven on a phone."""
    points = page.locator("#item-mental_demand .likert-point")
    expect(points).to_have_count(21)
    boxes = [points.nth(i).bounding_box() for i in range(21)]
    rows = sorted({round(b["y"]) for b in boxes if b})
    for i, box in enumerate(boxes):
        assert box is not None
        expect(points.nth(i).locator("input[type=radio]")).to_be_visible()
        expect(points.nth(i).locator(".likert-value")).to_have_text(str(i + 1))
        if device == "phone":
            assert box["width"] >= 40 and box["height"] >= 48, box
    assert len(rows) == (3 if device == "phone" else 1), rows
    low = page.locator("#item-mental_demand .anchor-low").bounding_box()
    high = page.locator("#item-mental_demand .anchor-high").bounding_box()
    assert low and high and boxes[0] and boxes[20]
    assert low["y"] + low["height"] <= boxes[0]["y"] + 1  # "Very low" above the scale
    if device == "phone":
        assert high["y"] >= boxes[20]["y"] + boxes[20]["height"] - 1  # "Very high" below it
    else:
        assert high["y"] + high["height"] <= boxes[20]["y"] + 1


def photograph(browser: Browser, base_url: str, token: str, name: str, before=None) -> None:  # type: ignore[no-untyped-def]
    for device, scheme, viewport, options in VARIANTS:
        with open_page(browser, base_url, token, viewport, color_scheme=scheme, **options) as rater:
            page = rater.open().page
            expect(page.locator("#study")).to_be_visible()
            check_layout(page, device, viewport)
            if before is not None:
                before(page, device)
            page.screenshot(path=str(SCREENSHOTS / f"study-{name}-{device}-{scheme}.png"), full_page=True)


def test_the_pages_on_desktop_and_phone_in_light_and_dark(
    browser: Browser, live_server: str, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    token = make_participant(session_factory, real_segment, real_clip)

    photograph(browser, live_server, token, "consent")

    go_to(live_server, session_factory, token, SAMPLES)

    def playing(page: Page, device: str) -> None:
        page.wait_for_function(SAMPLES_PLAYING_JS)
        boxes = [f.bounding_box() for f in page.locator(".sample").all()]
        assert all(b and b["width"] >= 150 for b in boxes), boxes
        if device == "phone":  # two to a row
            assert boxes[0] and boxes[1] and abs(boxes[0]["y"] - boxes[1]["y"]) < 1
        page.wait_for_timeout(300)

    photograph(browser, live_server, token, "samples", playing)

    go_to(live_server, session_factory, token, TLX_1)

    def answered_but_one(page: Page, device: str) -> None:
        check_likert(page, device)
        for item, value in zip(TLX_PROMPTS, [15, 3, 0, 8, 13, 6]):
            if item != "temporal_demand":
                tlx_radio(page, item, value).click()
        page.get_by_role("button", name="Submit").click()
        expect(page.locator("#item-temporal_demand")).to_have_class(re.compile(r"\bis-missing\b"))
        page.wait_for_timeout(400)  # the smooth scroll to it

    photograph(browser, live_server, token, "questionnaire", answered_but_one)
    assert responses(session_factory, token) == []

    go_to(live_server, session_factory, token, BREAK)

    def counting(page: Page, device: str) -> None:
        expect(page.locator("#countdown")).to_have_text(re.compile(r"^\d+:\d\d$"))
        expect(page.get_by_role("button", name="Continue")).to_be_disabled()

    photograph(browser, live_server, token, "break", counting)

    go_to(live_server, session_factory, token, COMPARISON)

    def chosen(page: Page, device: str) -> None:
        page.locator('#item-more_demanding input[value="preference"]').check()
        page.locator('#item-more_difficult input[value="no difference"]').check()

    photograph(browser, live_server, token, "comparison", chosen)

    go_to(live_server, session_factory, token, THANKS)
    photograph(browser, live_server, token, "thanks")
