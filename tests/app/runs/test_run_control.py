"""Run control (app.runs.service): pause, resume and stop; archiving; which runs workers may
claim (trainer.store.claim_run); a dead worker's run; the page's buttons, the CLI; migration 0007.
Every test runs on SQLite and on PostgreSQL (the `backend` fixture)."""

from __future__ import annotations

import json
import re
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text
from sqlalchemy.orm import Session, sessionmaker

from app import cli
from app.conditions import RatingCondition, dump_conditions
from app.errors import Conflict
from app.experiments.service import get_experiment, set_archived
from app.experiments.records import assign, create_participant, create_run
from app.migrate import alembic_config, upgrade
from app.models import Experiment, Participant, Run, RunStatus, utcnow
from app.participants.capacity import MISSED_BEATS
from app.runs import service
from app.settings import Settings
from tests.app.conftest import page_csrf
from trainer import store
from trainer.heartbeat import beat

CONDITION = RatingCondition(n_classes=2, class_labels=("bad", "good"))


def _experiment(session: Session, name: str = "study") -> Experiment:
    experiment = Experiment(name=name, env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions([CONDITION]),
                            flow="study", total_steps=10_000)  # fmt: skip
    session.add(experiment)
    session.flush()
    return experiment


def _run(session: Session, experiment: Experiment, *, status: RunStatus = RunStatus.queued,
         participant: Participant | None = None, position: int = 0) -> Run:  # fmt: skip
    run = create_run(session, experiment=experiment, condition=CONDITION)
    run.status = status.value
    if participant is not None:
        assign(session, participant=participant, run=run, position=position)
    session.flush()
    return run


def _claim(session_factory: sessionmaker[Session], worker_id: str = "w", lease_s: float = 120.0) -> int | None:
    with session_factory() as session:
        run = store.claim_run(session, worker_id=worker_id, lease_s=lease_s)
        return None if run is None else run.id


def _status(session_factory: sessionmaker[Session], run_id: int) -> tuple[str, str | None, str | None]:
    with session_factory() as session:
        run = session.get(Run, run_id)
        assert run is not None
        return run.status, run.requested, run.worker_id


# --- pause, resume, stop -----------------------------------------------------------------------


def test_a_queued_run_pauses_resumes_and_stops_at_once_and_a_stopped_run_is_final(
    session_factory: sessionmaker[Session],
) -> None:
    with session_factory() as session:
        run_id = _run(session, _experiment(session)).id
        session.commit()
    with session_factory() as session:
        run = service.get_run(session, run_id)
        service.pause(session, run=run)
        assert (run.status, run.paused_by, service.actions(run)) == ("paused", "researcher", ("resume", "stop"))
        service.pause(session, run=run)  # a retry changes nothing
    assert _claim(session_factory) is None  # nobody claims a paused run
    with session_factory() as session:
        run = service.get_run(session, run_id)
        service.resume(session, run=run)
        assert (run.status, run.paused_by, service.actions(run)) == ("queued", None, ("pause", "stop"))
        service.stop(session, run=run)
        assert run.status == "stopped" and run.finished_at is not None and service.actions(run) == ()
        for action in (service.pause, service.resume):
            with pytest.raises(Conflict):
                action(session, run=run)
    assert _claim(session_factory) is None


def test_a_waiting_run_resumes_to_waiting_until_its_participant_starts(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session:
        experiment = _experiment(session)
        participant = create_participant(session, experiment=experiment)
        run = _run(session, experiment, status=RunStatus.waiting, participant=participant)
        service.pause(session, run=run)
        service.resume(session, run=run)
        assert run.status == "waiting"
        service.pause(session, run=run)
        participant.stage_started_at = utcnow()
        service.resume(session, run=run)
        assert run.status == "queued"


def test_a_running_run_gets_a_request_its_worker_honours_when_it_lets_the_run_go(
    session_factory: sessionmaker[Session],
) -> None:
    with session_factory() as session:
        run_id = _run(session, _experiment(session)).id
        session.commit()
    assert _claim(session_factory) == run_id
    with session_factory() as session:
        assert store.let_go_reason(session, run_id=run_id) is None
        run = service.get_run(session, run_id)
        service.pause(session, run=run)
        assert (run.status, run.requested) == ("running", "pause")
        assert service.state(run) == "running, pausing at the next rollout end"
        assert "pause" in (store.let_go_reason(session, run_id=run_id) or "")
        # Resume before the worker got there: the request is withdrawn.
        service.resume(session, run=run)
        assert (run.status, run.requested) == ("running", None)
        service.pause(session, run=run)
    with session_factory() as session:
        assert store.release_run(session, run_id=run_id, worker_id="w", env_steps=512) == RunStatus.paused
    assert _status(session_factory, run_id) == ("paused", None, None)
    assert _claim(session_factory) is None
    with session_factory() as session:
        service.resume(session, run=service.get_run(session, run_id))
    assert _claim(session_factory) == run_id  # resumed: claimed again (from its checkpoint)
    with session_factory() as session:
        service.stop(session, run=service.get_run(session, run_id))
        assert store.release_run(session, run_id=run_id, worker_id="w", env_steps=1024) == RunStatus.stopped
    with session_factory() as session:
        run = service.get_run(session, run_id)
        assert (run.status, run.requested, run.env_steps) == ("stopped", None, 1024) and run.finished_at is not None
    assert _claim(session_factory) is None


def test_a_yielding_worker_without_a_request_queues_the_run_again(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session:
        run_id = _run(session, _experiment(session)).id
        session.commit()
    assert _claim(session_factory) == run_id
    with session_factory() as session:
        assert store.release_run(session, run_id=run_id, worker_id="w", env_steps=10) == RunStatus.queued
        assert store.release_run(session, run_id=run_id, worker_id="w", env_steps=10) is None  # not ours now


# --- archiving, and runs nobody wants ---------------------------------------------------------------


def test_archiving_pauses_the_runs_and_unarchiving_resumes_those_it_paused(
    session_factory: sessionmaker[Session],
) -> None:
    with session_factory() as session:
        experiment = _experiment(session)
        running, queued, mine, done = (_run(session, experiment) for _ in range(4))
        done.status = RunStatus.done.value
        session.commit()
        ids = [running.id, queued.id, mine.id, done.id]
    assert _claim(session_factory) == ids[0]
    with session_factory() as session:
        service.pause(session, run=service.get_run(session, ids[2]))  # the researcher's own pause
        set_archived(session, experiment=get_experiment(session, experiment.id), archived=True)
        assert store.let_go_reason(session, run_id=ids[0]) == "a researcher asked to pause it"
    assert [_status(session_factory, i)[:2] for i in ids] == [
        ("running", "pause"), ("paused", None), ("paused", None), ("done", None)
    ]
    with session_factory() as session:
        assert store.release_run(session, run_id=ids[0], worker_id="w", env_steps=5) == RunStatus.paused
        with pytest.raises(Conflict):
            service.resume(session, run=service.get_run(session, ids[1]))  # restore the experiment first
    assert _claim(session_factory) is None
    with session_factory() as session:
        set_archived(session, experiment=get_experiment(session, experiment.id), archived=False)
    assert [_status(session_factory, i)[0] for i in ids] == ["queued", "queued", "paused", "done"]


def test_no_worker_claims_a_run_of_an_archived_experiment_or_of_participants_who_left(
    session_factory: sessionmaker[Session],
) -> None:
    with session_factory() as session:
        archived = _experiment(session, "archived")
        old = _run(session, archived)
        archived.archived = True  # archived before run control existed: its run is still queued
        live = _experiment(session, "live")
        declined, turned_away, stays = (create_participant(session, experiment=live) for _ in range(3))
        declined.declined_at = turned_away.turned_away_at = utcnow()
        stays.stage_started_at = utcnow()
        left = [_run(session, live, participant=p) for p in (declined, turned_away)]
        shared = _run(session, live, participant=turned_away, position=1)
        assign(session, participant=stays, run=shared, position=0)  # someone still labels it
        session.commit()
        unwanted = [old.id, *(r.id for r in left)]
        shared_id = shared.id
    assert _claim(session_factory) == shared_id
    assert _claim(session_factory, "w2") is None
    with session_factory() as session:
        for run_id in unwanted:
            assert store.let_go_reason(session, run_id=run_id) is not None
        assert store.let_go_reason(session, run_id=shared_id) is None
    assert [_status(session_factory, r)[0] for r in unwanted] == ["queued"] * 3


# --- a dead worker's run -----------------------------------------------------------------------------


def test_a_dead_workers_run_is_claimable_within_seconds_and_before_the_participants_other_runs(
    session_factory: sessionmaker[Session],
) -> None:
    with session_factory() as session:
        experiment = _experiment(session)
        participant = create_participant(session, experiment=experiment)
        participant.stage_started_at = utcnow()
        first = _run(session, experiment, participant=participant, position=0)
        later = [_run(session, experiment, participant=participant, position=i) for i in (1, 2)]
        session.commit()
        later_ids = [r.id for r in later]
        first_id = first.id
    # The dead worker held a later run (its lease good for two minutes more); the first is taken.
    with session_factory() as session:
        session.get(Run, first_id).status = RunStatus.done.value  # type: ignore[union-attr]
        session.commit()
    assert _claim(session_factory, "dead", lease_s=120) == later_ids[0]
    with session_factory() as session:
        beat(session, worker_id="dead", run_id=later_ids[0], beat_s=1.0, now=utcnow() - timedelta(seconds=2))
    # Alive (within MISSED_BEATS beats): its run is not taken.
    assert _claim(session_factory, "new") == later_ids[1]
    with session_factory() as session:
        store.release_run(session, run_id=later_ids[1], worker_id="new", env_steps=0)
        beat(session, worker_id="dead", run_id=later_ids[0], beat_s=1.0, now=utcnow() - timedelta(seconds=MISSED_BEATS + 1))
        # The dashboard and `status` see it queued, not running, once its worker is gone.
        assert service.release_orphans(session) == [later_ids[0]]
    status, _, worker = _status(session_factory, later_ids[0])
    assert (status, worker) == ("queued", None)
    # Begun runs of a participant come before the rest of the same need: the dead worker's first.
    assert _claim(session_factory, "new") == later_ids[0]


def test_a_dead_workers_run_with_a_pause_asked_is_paused_not_taken(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session:
        run_id = _run(session, _experiment(session)).id
        session.commit()
    assert _claim(session_factory, "dead") == run_id
    with session_factory() as session:
        beat(session, worker_id="dead", run_id=run_id, beat_s=1.0, now=utcnow() - timedelta(seconds=10))
        service.pause(session, run=service.get_run(session, run_id))
    assert _claim(session_factory, "new") is None
    assert _status(session_factory, run_id) == ("paused", None, None)


# --- who holds what: `status` and the dashboard ------------------------------------------------------


def _held_by_worker(session_factory: sessionmaker[Session]) -> tuple[int, int]:
    """An archived experiment whose run a live worker holds; returns (experiment, run)."""
    with session_factory() as session:
        experiment = _experiment(session, "old study")
        run_id = _run(session, experiment).id
        session.commit()
        experiment_id = experiment.id
    assert _claim(session_factory, "w1") == run_id
    with session_factory() as session:
        beat(session, worker_id="w1", run_id=run_id, beat_s=60.0)
        set_archived(session, experiment=get_experiment(session, experiment_id), archived=True)
    return experiment_id, run_id


@pytest.fixture
def env(settings: Settings, monkeypatch: pytest.MonkeyPatch) -> Settings:
    monkeypatch.setenv("DATABASE_URL", settings.database_url)
    return settings


def test_status_names_the_experiment_of_every_held_run_archived_ones_too(
    env: Settings, session_factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str]
) -> None:
    experiment_id, run_id = _held_by_worker(session_factory)
    assert cli.main(["status"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[-2:] == [
        "workers hold 1 run:",
        f"  w1: run {run_id} of experiment {experiment_id} (old study, archived), running, pausing at the next rollout end",
    ]
    assert cli.main(["status", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == []  # no experiment is live; held runs go with each
    assert cli.main(["status", str(experiment_id), "--json"]) == 0
    (status,) = json.loads(capsys.readouterr().out)
    assert status["held_runs"] == [{"worker": "w1", "run": run_id, "status": "running, pausing at the next rollout end",
                                    "experiment": experiment_id, "experiment_name": "old study", "archived": True}]


def test_runs_pause_resume_stop_from_the_shell(
    env: Settings, session_factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str]
) -> None:
    with session_factory() as session:
        run_id = _run(session, _experiment(session)).id
        session.commit()
    for args, out in (
        (["runs", "pause", str(run_id)], f"run {run_id}: paused\n"),
        (["runs", "resume", str(run_id)], f"run {run_id}: queued\n"),
        (["runs", "stop", str(run_id)], f"run {run_id}: stopped\n"),
    ):
        assert (cli.main(args), capsys.readouterr().out) == (0, out)
    assert cli.main(["runs", "resume", str(run_id)]) == 2
    assert capsys.readouterr().err == f"error: run {run_id} is stopped: only a paused run can be resumed\n"
    assert cli.main(["runs", "pause", "999"]) == 2
    assert capsys.readouterr().err == "error: no run 999\n"
    assert cli.main(["runs", "list"]) == 0
    header, row = (line.split("\t") for line in capsys.readouterr().out.splitlines())
    assert dict(zip(header, row))["status"] == "stopped"


def test_the_dashboard_names_the_experiment_of_every_held_run(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id, run_id = _held_by_worker(session_factory)
    with session_factory() as session:
        other = _experiment(session, "live study")
        session.commit()
    page = researcher_client.get(f"/experiments/{other.id}/dashboard")
    assert page.status_code == 200
    assert f"w1: run {run_id} of experiment {experiment_id} (old study, archived)" in page.text
    summary = researcher_client.get(f"/api/experiments/{other.id}/dashboard").json()
    assert summary["capacity"]["held_runs"][0]["archived"] is True


# --- the experiment page's buttons -------------------------------------------------------------------


def test_the_experiment_page_pauses_resumes_and_stops_runs_with_csrf(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    with session_factory() as session:
        experiment = _experiment(session)
        run_id = _run(session, experiment).id
        session.commit()
        experiment_id = experiment.id
    path = f"/experiments/{experiment_id}"

    def buttons() -> list[str]:
        page = researcher_client.get(path).text
        row = re.search(rf'<tr data-run="{run_id}">(.*?)</tr>', page, re.S)
        assert row is not None
        forms = re.findall(rf'<form class="inline" method="post" action="/runs/{run_id}/(\w+)">\s*'
                           r'<input type="hidden" name="csrf_token"', row.group(1))  # fmt: skip
        return forms

    assert buttons() == ["pause", "stop"]
    assert researcher_client.post(f"/runs/{run_id}/pause", follow_redirects=False).status_code == 403  # no CSRF
    assert _status(session_factory, run_id)[0] == "queued"
    token = page_csrf(researcher_client, path)
    response = researcher_client.post(f"/runs/{run_id}/pause", data={"csrf_token": token}, follow_redirects=False)
    assert (response.status_code, response.headers["location"]) == (303, f"{path}?notice=run-pause#runs")
    assert _status(session_factory, run_id)[0] == "paused" and buttons() == ["resume", "stop"]
    assert "Run paused" in researcher_client.get(response.headers["location"]).text
    researcher_client.post(f"/runs/{run_id}/resume", data={"csrf_token": token})
    assert _status(session_factory, run_id)[0] == "queued"
    researcher_client.post(f"/runs/{run_id}/stop", data={"csrf_token": token})
    assert _status(session_factory, run_id)[0] == "stopped" and buttons() == []
    refused = researcher_client.post(f"/runs/{run_id}/resume", data={"csrf_token": token})
    assert refused.status_code == 409 and "only a paused run can be resumed" in refused.text


# --- migration 0007 ----------------------------------------------------------------------------------


def test_migration_0007_pauses_archived_experiments_runs_and_downgrades(
    unmigrated_database_url: str
) -> None:
    from alembic import command

    url = unmigrated_database_url
    upgrade(url, "0006")
    engine = create_engine(url)
    with engine.begin() as db:
        for i, archived in ((1, True), (2, False)):
            db.execute(text("INSERT INTO experiment (id, name, env_id, env_kwargs, instructions, conditions, total_steps, "
                            "queue_size, retrain_every, query_selection, flow, condition_minutes, break_minutes, "
                            "practice_queries, ground_truth_meaningful, trainer_config, created_at, archived) VALUES "
                            "(:i, 'e', 'Hopper-v5', '{}', '', '[]', 10, 1, 1, 'uniform', 'open', 1, 1, 0, true, '{}', "
                            ":now, :archived)"), {"i": i, "now": utcnow(), "archived": archived})  # fmt: skip
            db.execute(text("INSERT INTO run (id, experiment_id, feedback_kind, class_labels, status, env_steps, "
                            "total_steps, seed, created_at) VALUES (:i, :i, 'preference', '[]', 'queued', 0, 10, 0, :now)"),
                       {"i": i, "now": utcnow()})  # fmt: skip
    upgrade(url)
    with engine.connect() as db:
        rows = db.execute(text("SELECT id, status, paused_by, requested FROM run ORDER BY id")).all()
    assert [tuple(r) for r in rows] == [(1, "paused", "archive", None), (2, "queued", None, None)]
    command.downgrade(alembic_config(url), "0006")
    with engine.connect() as db:
        assert [tuple(r) for r in db.execute(text("SELECT id, status FROM run ORDER BY id"))] == [(1, "queued"), (2, "queued")]
    engine.dispose()
    upgrade(url)  # and up again
