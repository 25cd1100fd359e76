"""What a paid crowd study relies on: a Prolific link takes only Prolific ids and knows a person
by their id in any case; every session id a person came with is kept and exported; the code a
last page showed is stored when it is shown, so that changing the codes later rewrites nothing."""

from __future__ import annotations

import csv
import io
import json
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text
from sqlalchemy.orm import Session, sessionmaker

from app import cli
from app.enrolment import service as enrolment
from app.errors import Conflict, Invalid
from app.export import tables
from app.migrate import alembic_config, upgrade
from app.models import Experiment, Participant, utcnow
from app.participants import flow
from app.settings import Settings
from tests.app.conftest import page_csrf
from tests.app.enrolment.test_service import arrive, make_experiment, participants, places_taken, token_of

PID = "5f1e2d3c4b5a69788796a5b4"
PROLIFIC_SETTINGS = {"platform": "prolific", "parameters": "PROLIFIC_PID, STUDY_ID, SESSION_ID"}


def open_link(session_factory: sessionmaker[Session], experiment_id: int, **settings: Any):  # type: ignore[no-untyped-def]
    data = {
        "cap": 10, "completion_url": enrolment.PROLIFIC_COMPLETION_URL, "completion_code": "DONE1",
        "declined_code": "NOPE1", "full_code": "FULL1", **PROLIFIC_SETTINGS, **settings,
    }  # fmt: skip
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        assert experiment is not None
        return enrolment.open_link(session, experiment=experiment, data=enrolment.parse_link(data), now=utcnow())


def sessions_csv(session_factory: sessionmaker[Session], experiment_id: int) -> dict[str, dict[str, str]]:
    with session_factory() as session:
        data = b"".join(tables.iter_csv(session, experiment_id=experiment_id, table="sessions")).decode()
    return {r["external_id"]: r for r in csv.DictReader(io.StringIO(data))}


# --- Prolific ids --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad", ["5f1e2d3c4b5a69788796a5b", "5f1e2d3c4b5a69788796a5b4a", "5f1e2d3c4b5a69788796a5bg", "pid-1", "s1"]
)
def test_a_prolific_link_refuses_what_is_not_a_prolific_id_and_stores_nothing(
    client: TestClient, session_factory: sessionmaker[Session], bad: str
) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    response = arrive(client, link.slug, PROLIFIC_PID=bad, SESSION_ID="s1")
    assert response.status_code == 422
    assert "not a Prolific ID" in response.text and "24 characters" in response.text
    assert participants(session_factory, experiment_id) == [] and places_taken(session_factory, experiment_id) == 0


def test_on_a_prolific_link_the_same_id_in_capitals_is_the_same_person(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    first = token_of(arrive(client, link.slug, PROLIFIC_PID=PID.upper(), SESSION_ID="s1"))
    assert token_of(arrive(client, link.slug, PROLIFIC_PID=PID, SESSION_ID="s1")) == first
    assert token_of(arrive(client, link.slug, PROLIFIC_PID=f" {PID[:12].upper()}{PID[12:]} ")) == first
    (participant,) = participants(session_factory, experiment_id)
    assert participant.external_id == PID  # stored lower-case
    assert participant.url_params["PROLIFIC_PID"] == PID.upper()  # what the platform sent, kept as sent
    assert places_taken(session_factory, experiment_id) == 1


@pytest.mark.parametrize("platform", ["", "mturk"])
def test_other_platforms_take_ids_as_sent(client: TestClient, session_factory: sessionmaker[Session], platform: str) -> None:
    experiment_id = make_experiment(session_factory)
    id_name = "workerId" if platform == "mturk" else "PROLIFIC_PID"
    link = open_link(session_factory, experiment_id, platform=platform, parameters=id_name)
    upper = token_of(arrive(client, link.slug, **{id_name: "A1B2C3"}))
    lower = token_of(arrive(client, link.slug, **{id_name: "a1b2c3"}))
    assert upper != lower
    assert [p.external_id for p in participants(session_factory, experiment_id)] == ["A1B2C3", "a1b2c3"]


def test_a_platform_link_starts_with_the_platforms_id_and_keeps_its_platform_once_someone_enrolled(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    with pytest.raises(Invalid, match="a Prolific link's first URL parameter is PROLIFIC_PID"):
        enrolment.parse_link({"cap": 5, "platform": "prolific", "parameters": "workerId", "completion_code": "C"})
    with pytest.raises(Invalid, match="Platform: choose Prolific, MTurk or Other"):
        enrolment.parse_link({"cap": 5, "platform": "upwork", "parameters": "PROLIFIC_PID"})
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id, platform="")
    open_link(session_factory, experiment_id)  # nobody yet: may change
    token_of(arrive(client, link.slug, PROLIFIC_PID=PID))
    with pytest.raises(Conflict, match="its platform can no longer change"):
        open_link(session_factory, experiment_id, platform="")
    with session_factory() as session:
        assert enrolment.get_link(session, experiment_id=experiment_id).platform == "prolific"  # type: ignore[union-attr]


def test_the_platform_is_set_on_the_experiment_page_and_from_the_shell(
    researcher_client: TestClient, session_factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str],
    settings: Settings, monkeypatch: pytest.MonkeyPatch,
) -> None:
    experiment_id = make_experiment(session_factory)
    page = researcher_client.get(f"/experiments/{experiment_id}")
    assert '<option value="prolific" selected>Prolific</option>' in page.text  # a new link: Prolific's settings
    form = {"cap": "30", "platform": "prolific", "parameters": "PROLIFIC_PID, STUDY_ID, SESSION_ID",
            "completion_url": enrolment.PROLIFIC_COMPLETION_URL, "completion_code": "C0DE"}  # fmt: skip
    csrf = page_csrf(researcher_client, f"/experiments/{experiment_id}")
    bad = researcher_client.post(
        f"/experiments/{experiment_id}/enrolment", data={**form, "parameters": "workerId", "csrf_token": csrf}
    )
    assert bad.status_code == 422 and "first URL parameter is PROLIFIC_PID" in bad.text
    with session_factory() as session:
        assert enrolment.get_link(session, experiment_id=experiment_id) is None  # nothing stored
    saved = researcher_client.post(
        f"/experiments/{experiment_id}/enrolment", data={**form, "csrf_token": csrf}, follow_redirects=True
    )
    assert saved.status_code == 200 and "Platform: Prolific." in saved.text
    other = make_experiment(session_factory)
    monkeypatch.setenv("DATABASE_URL", settings.database_url)
    assert cli.main(["enrolment", "open", str(other), "--cap", "5", "--platform", "mturk", "--json"]) == 0
    assert '"platform": "mturk"' in capsys.readouterr().out
    with session_factory() as session:
        link = enrolment.get_link(session, experiment_id=other)
        assert link is not None and (link.platform, link.parameters[0]) == ("mturk", "workerId")


# --- session ids -------------------------------------------------------------------------------


def test_every_session_id_a_person_came_with_is_kept_and_exported(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    token = token_of(arrive(client, link.slug, PROLIFIC_PID=PID, SESSION_ID="6a0b1c2d3e4f5a6b7c8d9e0f"))
    # A reload, a second device, the first device again, and an arrival without a session id.
    for session_id in ["6a0b1c2d3e4f5a6b7c8d9e0f", "7b0b1c2d3e4f5a6b7c8d9e0f", "6a0b1c2d3e4f5a6b7c8d9e0f", ""]:
        assert token_of(arrive(client, link.slug, PROLIFIC_PID=PID, SESSION_ID=session_id)) == token
    (participant,) = participants(session_factory, experiment_id)
    assert participant.session_ids == ["6a0b1c2d3e4f5a6b7c8d9e0f", "7b0b1c2d3e4f5a6b7c8d9e0f"]
    assert participant.url_params["SESSION_ID"] == "6a0b1c2d3e4f5a6b7c8d9e0f"  # the first arrival's, as before
    row = sessions_csv(session_factory, experiment_id)[PID]
    assert row["session_ids"] == "6a0b1c2d3e4f5a6b7c8d9e0f;7b0b1c2d3e4f5a6b7c8d9e0f"
    assert row["url_SESSION_ID"] == "6a0b1c2d3e4f5a6b7c8d9e0f"
    # A session id no platform sends is not kept, and never keeps them from their session; a new
    # arrival with one is refused, as any parameter no platform sends.
    assert token_of(arrive(client, link.slug, PROLIFIC_PID=PID, SESSION_ID="<b>")) == token
    assert participants(session_factory, experiment_id)[0].session_ids == participant.session_ids
    assert arrive(client, link.slug, PROLIFIC_PID="e" * 24, SESSION_ID="<b>").status_code == 422
    assert len(participants(session_factory, experiment_id)) == 1


def test_an_mturk_link_keeps_each_assignment(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id, platform="mturk", parameters="workerId, assignmentId, hitId",
                     completion_url="")  # fmt: skip
    token = token_of(arrive(client, link.slug, workerId="W1", assignmentId="A1", hitId="H"))
    assert token_of(arrive(client, link.slug, workerId="W1", assignmentId="A2", hitId="H")) == token
    assert sessions_csv(session_factory, experiment_id)["W1"]["session_ids"] == "A1;A2"


# --- the code shown, stored when shown -------------------------------------------------------------


def _reach_the_end(session: Session, participant: Participant) -> None:
    flow.enter_stage(session, participant=participant, index=flow.stages_of(session, participant)[-1].index, now=utcnow())


def test_the_code_a_last_page_showed_stays_when_the_codes_change_later(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    ids = {"done": "a" * 24, "declined": "b" * 24, "away": "c" * 24, "working": "d" * 24}
    tokens = {name: token_of(arrive(client, link.slug, PROLIFIC_PID=pid)) for name, pid in ids.items()}
    with session_factory() as session:
        people = {p.external_id: p for p in session.query(Participant).filter_by(experiment_id=experiment_id)}
        _reach_the_end(session, people[ids["done"]])
        enrolment.decline(session, participant=people[ids["declined"]], from_stage=0, now=utcnow())
        enrolment.turn_away(session, participant=people[ids["away"]], now=utcnow())
        stored = {name: (people[pid].code_shown, people[pid].code_kind) for name, pid in ids.items()}
    assert stored == {"done": ("DONE1", "completion"), "declined": ("NOPE1", "declined"),
                      "away": ("FULL1", "full"), "working": (None, None)}  # fmt: skip
    before = sessions_csv(session_factory, experiment_id)
    open_link(session_factory, experiment_id, completion_code="DONE2", declined_code="NOPE2", full_code="FULL2")
    after = sessions_csv(session_factory, experiment_id)
    for name in ("done", "declined", "away"):
        assert (after[ids[name]]["code_shown"], after[ids[name]]["code_kind"]) == stored[name]
        assert after[ids[name]] == before[ids[name]]
        page = client.get(f"/p/{tokens[name]}").text  # a reload shows what it showed the first time
        assert f">{stored[name][0]}<" in page and f"cc={stored[name][0]}" in page
    # Who is still in the study gets the codes as they are when they reach their last page.
    assert after[ids["working"]]["code_shown"] == ""
    with session_factory() as session:
        working = session.query(Participant).filter_by(external_id=ids["working"]).one()
        _reach_the_end(session, working)
    assert sessions_csv(session_factory, experiment_id)[ids["working"]]["code_shown"] == "DONE2"


def test_who_reached_the_end_before_codes_were_stored_gets_them_worked_out(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    """A participant who ended before migration 0008 has no stored code: the export and the page
    work it out from the link's settings, as they did before."""
    experiment_id = make_experiment(session_factory)
    link = open_link(session_factory, experiment_id)
    token = token_of(arrive(client, link.slug, PROLIFIC_PID=PID))
    with session_factory() as session:
        participant = session.query(Participant).filter_by(experiment_id=experiment_id).one()
        enrolment.decline(session, participant=participant, from_stage=0, now=utcnow())
        participant.code_shown = participant.code_kind = None
        session.commit()
    row = sessions_csv(session_factory, experiment_id)[PID]
    assert (row["code_shown"], row["code_kind"]) == ("NOPE1", "declined")
    assert ">NOPE1<" in client.get(f"/p/{token}").text


# --- migration 0008 ------------------------------------------------------------------------------------


def test_migration_0008_keeps_the_first_session_id_and_downgrades(
    unmigrated_database_url: str
) -> None:
    from alembic import command

    url = unmigrated_database_url
    upgrade(url, "0007")
    engine = create_engine(url)
    with engine.begin() as db:
        db.execute(text("INSERT INTO experiment (id, name, env_id, env_kwargs, instructions, conditions, total_steps, "
                        "queue_size, retrain_every, query_selection, flow, condition_minutes, break_minutes, "
                        "practice_queries, ground_truth_meaningful, trainer_config, created_at, archived) VALUES "
                        "(1, 'e', 'Hopper-v5', '{}', '', '[]', 10, 1, 1, 'uniform', 'study', 1, 1, 0, true, '{}', "
                        ":now, false)"), {"now": utcnow()})  # fmt: skip
        for i, params in ((1, '{"PROLIFIC_PID": "p1", "SESSION_ID": "s1"}'), (2, '{"PROLIFIC_PID": "p2"}'), (3, None)):
            db.execute(text("INSERT INTO participant (id, token, code, experiment_id, stage_index, created_at, "
                            "external_id, url_params) VALUES (:i, :t, :c, 1, 0, :now, :e, :p)"),
                       {"i": i, "t": f"t{i}", "c": f"c{i}", "now": utcnow(), "e": f"p{i}" if params else None,
                        "p": params})  # fmt: skip
    upgrade(url)
    with engine.connect() as db:
        rows = db.execute(text("SELECT id, session_ids, code_shown, code_kind FROM participant ORDER BY id")).all()
        consent = db.execute(text("SELECT consent_text FROM experiment")).scalar()
    as_list = [(r[0], r[1] if r[1] is None or isinstance(r[1], list) else json.loads(r[1]), r[2], r[3]) for r in rows]
    assert as_list == [(1, ["s1"], None, None), (2, None, None, None), (3, None, None, None)]
    assert consent == ""
    command.downgrade(alembic_config(url), "0007")
    with engine.connect() as db:
        assert db.execute(text("SELECT count(*) FROM participant")).scalar() == 3
    engine.dispose()
    upgrade(url)  # and up again
