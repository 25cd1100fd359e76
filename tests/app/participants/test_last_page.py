"""The last page says how the study ended for this participant: who declined or was turned away sees
no "Step 11 of 11", whether they came through the link or were added by hand; only who did the
study has a "completion code", and who failed the attention checks gets "your code"."""

from __future__ import annotations

import random

from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition, dump_conditions
from app.enrolment import service as enrolment
from app.experiments import balancing
from app.models import AttentionCheck, Experiment, Label, Participant, Query, utcnow
from app.participants import flow
from tests.conftest import add_rating_queries
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData

CODES = {"completion_code": "DONE1", "declined_code": "NOPE2", "failed_check_code": "FAIL3", "full_code": "FULL4"}


def _study(session: Session) -> tuple[Experiment, str]:
    experiment = Experiment(
        name="crowd", env_id="HalfCheetah-v5", env_kwargs={}, flow="study", practice_queries=0,
        conditions=dump_conditions([RatingCondition(n_classes=2)]), break_minutes=0,
        questionnaire_after_condition="", questionnaire_final="", attention_min_pass_rate=0.5,
    )  # fmt: skip
    session.add(experiment)
    session.commit()
    link = enrolment.open_link(
        session, experiment=experiment, now=utcnow(),
        data=enrolment.parse_link({"cap": 10, "parameters": "PROLIFIC_PID",
                                   "completion_url": enrolment.PROLIFIC_COMPLETION_URL, **CODES}),
    )  # fmt: skip
    return experiment, link.slug


def _to_the_end(session: Session, participant: Participant) -> None:
    flow.enter_stage(session, participant=participant, index=flow.stages_of(session, participant)[-1].index, now=utcnow())


def test_who_did_the_study_has_a_completion_code_and_who_failed_the_checks_has_a_code(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    with session_factory() as session:
        experiment, slug = _study(session)
        done = enrolment.enrol(session, slug=slug, params={"PROLIFIC_PID": "p-done"}, now=utcnow()).participant
        failed = enrolment.enrol(session, slug=slug, params={"PROLIFIC_PID": "p-failed"}, now=utcnow()).participant
        (query_id,) = add_rating_queries(
            session, run_id=failed.assignments[0].run_id, segment=real_segment, clip=real_clip, n=1
        )
        query = session.get(Query, query_id)
        assert query is not None
        check = AttentionCheck(experiment_id=experiment.id, condition="rating-2", clip_id=query.clip_a_id, expected_class=0)
        session.add(check)
        session.flush()
        query.attention_check_id, query.status, query.participant_id = check.id, "answered", failed.id
        session.add(Label(client_id="check-1", query_id=query_id, participant_id=failed.id, run_id=query.run_id,
                          rating=1, attention_check=True, answered_at=utcnow()))  # fmt: skip
        session.commit()
        for participant in (done, failed):
            _to_the_end(session, participant)
        tokens = {"done": done.token, "failed": failed.token}
    page = client.get(f"/p/{tokens['done']}").text
    assert "Thank you!" in page and "Your completion code:" in page and ">DONE1<" in page
    page = client.get(f"/p/{tokens['failed']}").text
    assert "Your code:" in page and ">FAIL3<" in page and "completion code" not in page
    assert "study-step" in page  # they went through the steps


def test_who_declined_or_was_turned_away_sees_no_step_count_with_a_link_or_without(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    with session_factory() as session:
        experiment, slug = _study(session)
        declined = enrolment.enrol(session, slug=slug, params={"PROLIFIC_PID": "p-no"}, now=utcnow()).participant
        away = enrolment.enrol(session, slug=slug, params={"PROLIFIC_PID": "p-away"}, now=utcnow()).participant
        enrolment.decline(session, participant=declined, from_stage=0, now=utcnow())
        enrolment.turn_away(session, participant=away, now=utcnow())
        balancing.add_participants(session, experiment=experiment, n=1, rng=random.Random(0))
        by_hand = session.query(Participant).filter_by(experiment_id=experiment.id, external_id=None).one()
        tokens = {"declined": declined.token, "away": away.token, "by_hand": by_hand.token}
    # Added by hand, they have no decline button, and the endpoint refuses them too
    # (tests/app/enrolment/test_enrolment.py): their page is still the consent page.
    refused = client.post(f"/p/{tokens['by_hand']}/decline", data={"from_stage": "0"})
    assert (refused.status_code, refused.json()["code"]) == (409, "decline_not_offered")
    assert 'id="consent-form"' in client.get(f"/p/{tokens['by_hand']}").text
    # One who declined before the endpoint refused them: their last page says so, with neither a
    # code nor a step count.
    with session_factory() as session:
        by_hand = session.query(Participant).filter_by(token=tokens["by_hand"]).one()
        by_hand.declined_at, by_hand.stage_index = utcnow(), flow.stages_of(session, by_hand)[-1].index
        session.commit()
    for name, heading, code in [("declined", "You chose not to take part", "NOPE2"),
                                ("away", "The study is full right now", "FULL4"),
                                ("by_hand", "You chose not to take part", None)]:  # fmt: skip
        page = client.get(f"/p/{tokens[name]}").text
        assert f"<title>{heading.removesuffix(' right now')}" in page
        assert heading in page and "study-step" not in page and "Step " not in page and "Thank you!" not in page
        assert ("Your code:" in page and f">{code}<" in page) if code else "completion-code" not in page
        assert "completion code" not in page
