"""The dashboard for a crowd study: each participant's platform id and pauses, who declined or was
turned away named as such (not "Stage 10 · not started"), and the waiting warning styled as a notice."""

from __future__ import annotations

import random
from datetime import timedelta

from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from app.dashboard import service as dashboard
from app.enrolment import service as enrolment
from app.experiments import balancing
from app.models import Experiment, Participant, utcnow
from app.participants import flow, labelling
from tests.app.enrolment.test_service import make_experiment, open_link


def test_platform_ids_pauses_and_who_left_are_on_the_dashboard(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory, practice_queries=0)
    link = open_link(session_factory, experiment_id)
    now = utcnow()
    with session_factory() as session:
        people = {
            name: enrolment.enrol(session, slug=link.slug, params={"PROLIFIC_PID": f"pid-{name}"}, now=now).participant
            for name in ("declined", "away", "waiting")
        }  # fmt: skip
        experiment = session.get(Experiment, experiment_id)
        assert experiment is not None
        balancing.add_participants(session, experiment=experiment, n=1, rng=random.Random(0))
        enrolment.decline(session, participant=people["declined"], from_stage=0, now=now)
        enrolment.turn_away(session, participant=people["away"], now=now)
        waiting = people["waiting"]
        flow.start(session, participant=waiting, now=now)
        index = next(s.index for s in flow.stages_of(session, waiting) if s.kind == "condition")
        flow.enter_stage(session, participant=waiting, index=index, now=now)  # no clips: the clock stands still
        later = now + timedelta(minutes=3)
        assert labelling.next_queries(session, participant=waiting, now=later).queries == []
        board = dashboard.build(session, experiment_id=experiment_id, now=later)
        fields = dashboard.fields(board)
        summary = dashboard.summary(board)
        ids = {p.id: p.external_id for p in session.query(Participant).filter_by(experiment_id=experiment_id)}

    by_person = {ids[a.participant_id]: a for a in board.rates if a.position == 0}
    assert set(by_person) == {"pid-declined", "pid-away", "pid-waiting", None}
    stage = {pid: fields[f"a-{a.assignment_id}-stage"] for pid, a in by_person.items()}
    assert stage["pid-declined"] == "declined" and stage["pid-away"] == "turned away (full)"
    assert stage["pid-waiting"] == str(by_person["pid-waiting"].stage_index)
    pauses = fields[f"a-{by_person['pid-waiting'].assignment_id}-pauses"]
    assert pauses == "1 (3.0 min)"  # paused since the condition began, no clip yet
    assert fields[f"a-{by_person['pid-declined'].assignment_id}-pauses"] == "0"
    (entry,) = [a for a in summary["assignments"] if a["id"] == by_person["pid-away"].assignment_id]
    assert (entry["external_id"], entry["left"]) == ("pid-away", "turned away (full)")

    page = researcher_client.get(f"/experiments/{experiment_id}/dashboard").text
    table = page[page.index('<table class="rates">'):]
    assert '<th scope="col">Platform id</th>' in table and ">Pauses</th>" in table
    assert "<code>pid-away</code>" in table and "added by hand" in table
    assert ">turned away (full)</span>" in table and ">declined</span>" in table


def test_the_waiting_warning_is_a_notice_and_hidden_while_nobody_waits(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory, practice_queries=0)
    page = researcher_client.get(f"/experiments/{experiment_id}/dashboard").text
    # Nobody waits: an empty notice, which the style sheet hides (.notice:empty).
    assert '<p class="notice notice-warning capacity-warning" role="alert" data-key="capacity-warning"></p>' in page
    link = open_link(session_factory, experiment_id)
    with session_factory() as session:
        participant = enrolment.enrol(session, slug=link.slug, params={"PROLIFIC_PID": "p1"}, now=utcnow()).participant
        flow.start(session, participant=participant, now=utcnow())
        index = next(s.index for s in flow.stages_of(session, participant) if s.kind == "condition")
        flow.enter_stage(session, participant=participant, index=index, now=utcnow())
    page = researcher_client.get(f"/experiments/{experiment_id}/dashboard").text
    assert ('<p class="notice notice-warning capacity-warning" role="alert" data-key="capacity-warning">'
            "1 participant waits for clips: no trainer worker is alive") in page  # fmt: skip
    css = researcher_client.get("/static/researcher.css").text
    assert ".notice-warning {" in css and ".notice:empty {" in css
