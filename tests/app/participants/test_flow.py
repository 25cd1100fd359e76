"""A participant's way through a two-condition study, over the JSON API, with server-kept timers."""

from __future__ import annotations

import csv
import io
import uuid
from datetime import timedelta

from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.experiments.records import create_participant
from app.main import create_app
from app.models import Assignment, Experiment, Label, Participant, QuestionnaireResponse, utcnow
from app.participants import flow
from app.settings import Settings
from tests.conftest import assign_conditions

NASA_TLX = {k: 5 for k in ("mental_demand", "physical_demand", "temporal_demand", "performance", "effort", "frustration")}


def make_study_participant(session_factory: sessionmaker[Session], real_segment, real_clip) -> str:
    """Rating (n=2) first, then preference; 1 practice query each; 30-minute conditions."""
    conditions = [RatingCondition(n_classes=2), PreferenceCondition()]
    with session_factory() as session:
        experiment = Experiment(
            name="study", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions(conditions),
            flow="study", practice_queries=1, condition_minutes=30, break_minutes=10,
            instructions="Rate **how well** it runs. <script>alert(1)</script>",
        )
        session.add(experiment)
        session.flush()
        participant = create_participant(session, experiment=experiment)
        assign_conditions(session, experiment=experiment, participant=participant, conditions=conditions,
                          segment=real_segment, clip=real_clip, n_queries=4)
        session.commit()
        return participant.token


def stage(client: TestClient, token: str) -> dict:
    r = client.get(f"/api/participant/{token}/stage")
    assert r.status_code == 200, r.text
    return r.json()


def advance(client: TestClient, token: str, from_stage: int):  # type: ignore[no-untyped-def]
    return client.post(f"/api/participant/{token}/advance", json={"from_stage": from_stage})


def label(client: TestClient, token: str, answer: dict):  # type: ignore[no-untyped-def]
    query = client.get(f"/api/participant/{token}/next")
    assert query.status_code == 200, query.text
    body = {"id": uuid.uuid4().hex, "query_id": query.json()["query_id"], **answer}
    return query.json(), client.post(f"/api/participant/{token}/labels", json=body)


def open_link(client: TestClient, token: str) -> None:
    """What the participant's browser does on opening the link (a reload does the same): get
    the page, and make the page's own call that starts the study, where the app has one."""
    assert client.get(f"/p/{token}").status_code == 200
    started = client.post(f"/api/participant/{token}/start")
    assert started.status_code in (200, 404, 405), started.text


def shift_clock(session_factory: sessionmaker[Session], token: str, minutes: float) -> None:
    """Make the server's stored start times `minutes` older: as if that much time passed."""
    delta = timedelta(minutes=minutes)
    with session_factory() as session:
        participant = session.scalars(select(Participant).where(Participant.token == token)).one()
        if participant.stage_started_at is not None:
            participant.stage_started_at -= delta
        for a in participant.assignments:
            a.started_at = a.started_at - delta if a.started_at else None
            a.ends_at = a.ends_at - delta if a.ends_at else None
        session.commit()


def test_stage_list_follows_the_experiment() -> None:
    experiment = Experiment(flow="study", practice_queries=2, break_minutes=10,
                            questionnaire_after_condition="nasa-tlx", questionnaire_final="comparison")
    kinds = [s.kind for s in flow.stages_for(experiment, 2)]
    assert kinds == ["consent", "samples", "practice", "condition", "questionnaire", "break",
                     "practice", "condition", "questionnaire", "questionnaire", "thanks"]
    experiment.practice_queries, experiment.break_minutes = 0, 0
    experiment.questionnaire_final = None
    kinds = [s.kind for s in flow.stages_for(experiment, 2)]
    assert kinds == ["consent", "samples", "condition", "questionnaire", "condition", "questionnaire", "thanks"]
    assert [s.kind for s in flow.stages_for(Experiment(flow="open"), 1)] == ["condition"]


def test_a_participant_goes_through_the_whole_study(
    client: TestClient, session_factory: sessionmaker[Session], settings: Settings, real_segment, real_clip
) -> None:
    token = make_study_participant(session_factory, real_segment, real_clip)
    page = client.get(f"/p/{token}")
    assert page.status_code == 200
    assert "<strong>how well</strong>" in page.text and "<script>alert" not in page.text
    assert stage(client, token)["kind"] == "consent"

    # Consent: required, and only through the consent endpoint.
    assert advance(client, token, 0).status_code == 409
    r = client.post(f"/api/participant/{token}/consent", json={"from_stage": 0, "consent": False})
    assert r.status_code == 422
    r = client.post(f"/api/participant/{token}/consent", json={"from_stage": 0, "consent": True})
    assert r.json()["kind"] == "samples"
    # No labels outside a labelling stage.
    assert client.get(f"/api/participant/{token}/next").status_code == 409

    # Practice: flagged, never trained on; ends after practice_queries labels.
    s = advance(client, token, 1).json()
    assert (s["kind"], s["position"], s["practice_left"]) == ("practice", 0, 1)
    query, r = label(client, token, {"rating": 1})
    assert query["practice"] is True and r.status_code == 201
    assert stage(client, token)["practice_left"] == 0
    assert client.get(f"/api/participant/{token}/next").status_code == 409

    # Condition 1 (rating), timed by the server.
    s = advance(client, token, 2).json()
    assert (s["kind"], s["condition"]["kind"]) == ("condition", "rating")
    assert 29 * 60 < s["seconds_left"] <= 30 * 60
    query, r = label(client, token, {"rating": 0})
    assert query["practice"] is False and r.status_code == 201
    assert advance(client, token, 3).status_code == 409  # still running
    shift_clock(session_factory, token, 31)
    query = client.get(f"/api/participant/{token}/next")
    assert query.status_code == 409 and "time is up" in query.json()["detail"]
    s = advance(client, token, 3).json()
    assert (s["kind"], s["questionnaire"]) == ("questionnaire", "nasa-tlx")

    # Questionnaire 1: validated, stored once.
    r = client.post(f"/api/participant/{token}/questionnaire", json={"from_stage": 4, "answers": {"effort": 99}})
    assert r.status_code == 422 and "mental_demand: an answer is required" in r.json()["detail"]
    body = {"from_stage": 4, "answers": NASA_TLX}
    assert client.post(f"/api/participant/{token}/questionnaire", json=body).json()["kind"] == "break"
    assert client.post(f"/api/participant/{token}/questionnaire", json=body).status_code == 200  # retry: no-op

    # The break: enforced, and it survives a server restart.
    assert advance(client, token, 5).status_code == 409
    restarted_app = create_app(settings)
    with TestClient(restarted_app) as restarted:
        s = stage(restarted, token)
        assert s["kind"] == "break" and 9 * 60 < s["seconds_left"] <= 10 * 60
    restarted_app.state.engine.dispose()
    shift_clock(session_factory, token, 10)

    # Condition 2 (preference).
    assert advance(client, token, 5).json()["kind"] == "practice"
    label(client, token, {"preference": 0.5})
    s = advance(client, token, 6).json()
    assert (s["kind"], s["condition"]["kind"]) == ("condition", "preference")
    _, r = label(client, token, {"preference": 1})
    assert r.status_code == 201
    shift_clock(session_factory, token, 31)
    assert advance(client, token, 7).json()["kind"] == "questionnaire"
    client.post(f"/api/participant/{token}/questionnaire", json={"from_stage": 8, "answers": NASA_TLX})

    # The comparison questionnaire names the participant's conditions.
    page = client.get(f"/p/{token}")
    assert "rating" in page.text and "preference" in page.text
    answers = {"more_demanding": "preference", "more_difficult": "preference", "more_insecure": "no difference",
               "more_discouraged": "preference", "more_successful": "rating", "preferred": "rating",
               "why": "quicker"}
    bad = client.post(f"/api/participant/{token}/questionnaire",
                      json={"from_stage": 9, "answers": {**answers, "preferred": "neither"}})
    assert bad.status_code == 422
    s = client.post(f"/api/participant/{token}/questionnaire", json={"from_stage": 9, "answers": answers}).json()
    assert s["kind"] == "thanks" and s["index"] == s["total"] - 1
    assert advance(client, token, 10).status_code == 409

    with session_factory() as session:
        labels = session.execute(select(Label.practice, Label.rating, Label.preference).order_by(Label.id)).all()
        assert labels == [(True, 1, None), (False, 0, None), (True, None, 0.5), (False, None, 1.0)]
        responses = session.scalars(select(QuestionnaireResponse).order_by(QuestionnaireResponse.id)).all()
        assert [r.questionnaire for r in responses] == ["nasa-tlx", "nasa-tlx", "comparison"]
        assert responses[2].answers["why"] == "quicker"
        assignments = session.scalars(select(Assignment).order_by(Assignment.position)).all()
        assert all(a.started_at and a.ends_at and a.finished_at for a in assignments)
        assert all(a.ends_at - a.started_at == timedelta(minutes=30) for a in assignments)
        assert session.scalars(select(Experiment.started_at)).one() is not None


def test_a_stale_advance_is_refused_and_a_retry_is_harmless(
    client: TestClient, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    token = make_study_participant(session_factory, real_segment, real_clip)
    client.get(f"/p/{token}")
    client.post(f"/api/participant/{token}/consent", json={"from_stage": 0, "consent": True})
    assert advance(client, token, 1).json()["index"] == 2
    assert advance(client, token, 1).json()["index"] == 2  # the same request again
    assert advance(client, token, 0).status_code == 409
    assert advance(client, token, 5).status_code == 409


def test_unknown_token_and_malformed_bodies(client: TestClient, session_factory, real_segment, real_clip) -> None:
    token = make_study_participant(session_factory, real_segment, real_clip)
    assert client.get("/api/participant/nope/stage").status_code == 404
    assert client.post(f"/api/participant/{token}/advance", json={"from_stage": "0"}).status_code == 422
    assert client.post(f"/api/participant/{token}/consent", json={"from_stage": 0}).status_code == 422
    assert client.get(f"/api/participant/{token}/samples/12345.mp4").status_code == 404


def test_advancing_past_a_timed_open_condition_is_refused(
    client: TestClient, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    from tests.conftest import make_study

    study = make_study(session_factory, condition=RatingCondition(n_classes=2), segment=real_segment,
                       clip=real_clip, ends_at=utcnow() - timedelta(seconds=1))
    r = advance(client, study.token, 0)
    assert r.status_code == 409 and r.json()["detail"] == "this is the last stage"


def test_first_visit_in_the_open_flow_keeps_the_condition_open(
    researcher_client: TestClient, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    """The demo's path: open the link, rate, undo, skip; the condition is still labelling."""
    from tests.conftest import make_study

    study = make_study(session_factory, condition=RatingCondition(n_classes=2), segment=real_segment, clip=real_clip)
    client = researcher_client
    open_link(client, study.token)
    for rating in (0, 1, 1):
        assert label(client, study.token, {"rating": rating})[1].status_code == 201
    assert client.delete(f"/api/participant/{study.token}/labels/last").status_code == 200
    assert label(client, study.token, {"skip": True})[1].status_code == 201
    open_link(client, study.token)  # a reload changes nothing

    with session_factory() as session:
        participant = session.scalars(select(Participant).where(Participant.token == study.token)).one()
        assert participant.assignments[0].finished_at is None
        code = participant.code
    dashboard = client.get(f"/api/experiments/{study.experiment_id}/dashboard").json()
    mine = [a for a in dashboard["assignments"] if a["participant_code"] == code]
    assert [(a["state"], a["labels"], a["skipped"]) for a in mine] == [("labelling", 2, 1)]
    assert mine[0]["labels_per_minute"] > 0
    sessions = client.get(f"/experiments/{study.experiment_id}/export/sessions.csv").text
    row = next(r for r in csv.DictReader(io.StringIO(sessions)) if r["participant_code"] == code)
    assert (row["condition_1_finished_at"], row["condition_1_labels"], row["condition_1_skipped"]) == ("", "2", "1")
