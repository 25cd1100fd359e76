"""Run control on real processes: `python -m app runs pause|resume|stop` and archiving reach a
real `python -m trainer` worker, which checkpoints and lets its run go at the next rollout end;
a killed worker's run is queued again within seconds of its heartbeat stopping, long before its
lease runs out. On SQLite and on PostgreSQL."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from datetime import datetime, timedelta
from pathlib import Path

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition, dump_conditions
from app.experiments.service import get_experiment, set_archived
from app.experiments.records import create_run
from app.models import Checkpoint, Experiment, Run, WorkerHeartbeat, utcnow
from app.participants.capacity import MISSED_BEATS
from app.runs import service
from app.settings import Settings
from tests.conftest import CLASSES, EAGER_PPO, SMALL_CLIPS
from tests.integration.processes import ROOT, Process, start_worker, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite", "postgresql"], indirect=True)]

# Dead after MISSED_BEATS * BEAT_S = 12 s without a beat: within seconds, against a 300 s lease, and
# far past the few seconds a loaded host has delayed a live worker's beats.
BEAT_S = 2.0
LEASE_S = 300.0  # far longer than the takeover may take: it must not wait for the lease


def _experiment(session_factory: sessionmaker[Session]) -> tuple[int, int]:
    condition = RatingCondition(n_classes=len(CLASSES), class_labels=tuple(CLASSES))
    with session_factory() as session:
        experiment = Experiment(
            name="run control", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions([condition]),
            flow="open", segment_seconds=1.5, total_steps=1_000_000, queue_size=2, retrain_every=50,
            trainer_config={"ppo": {"n_steps": 256, "batch_size": 64, "n_epochs": 1, "n_envs": 1, **EAGER_PPO}, "lease_s": LEASE_S,
                            "render": SMALL_CLIPS},
        )  # fmt: skip
        session.add(experiment)
        session.flush()
        run = create_run(session, experiment=experiment, condition=condition)
        session.commit()
        return experiment.id, run.id


def _run(session_factory: sessionmaker[Session], run_id: int) -> Run:
    with session_factory() as session:
        run = session.get(Run, run_id)
        assert run is not None
        session.expunge(run)
        return run


def _newest_checkpoint(session_factory: sessionmaker[Session], run_id: int) -> Checkpoint | None:
    with session_factory() as session:
        return session.scalars(
            select(Checkpoint).where(Checkpoint.run_id == run_id).order_by(Checkpoint.version.desc()).limit(1)
        ).first()


def _heartbeat_run(session_factory: sessionmaker[Session], worker_id: str) -> int | None:
    with session_factory() as session:
        row = session.get(WorkerHeartbeat, worker_id)
        return None if row is None else row.run_id


def _seen_at(session_factory: sessionmaker[Session], worker_id: str) -> datetime:
    with session_factory() as session:
        row = session.get(WorkerHeartbeat, worker_id)
        assert row is not None
        return row.seen_at


def _cli(settings: Settings, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app", *args], cwd=ROOT, capture_output=True, text=True, timeout=120, check=False,
        env={**os.environ, "DATABASE_URL": settings.database_url},
    )


def _training(session_factory: sessionmaker[Session], run_id: int, worker: Process, since: int = 0) -> None:
    def trains() -> bool:
        assert worker.alive(), worker.output()
        run = _run(session_factory, run_id)
        return run.status == "running" and run.worker_id == worker.name.split(":")[1] and run.env_steps > since

    wait_for(trains, timeout_s=300, interval_s=0.2, what=f"run {run_id} to train\n{worker.output()}")


def _let_go(session_factory: sessionmaker[Session], run_id: int, status: str, worker: Process) -> Run:
    """Wait until the worker let the run go as `status`, after a checkpoint at its last step."""
    wait_for(lambda: _run(session_factory, run_id).status == status, timeout_s=240, interval_s=0.2,
             what=f"run {run_id} to be {status}\n{worker.output()}")  # fmt: skip
    run = _run(session_factory, run_id)
    checkpoint = _newest_checkpoint(session_factory, run_id)
    assert checkpoint is not None and checkpoint.env_steps == run.env_steps > 0, (checkpoint, run.env_steps)
    assert (run.worker_id, run.requested) == (None, None)
    wait_for(lambda: _heartbeat_run(session_factory, worker.name.split(":")[1]) is None, timeout_s=30,
             what="the worker to poll again")  # fmt: skip
    return run


def test_pause_resume_archive_and_stop_reach_a_real_worker_at_its_next_rollout_end(
    settings: Settings, session_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    experiment_id, run_id = _experiment(session_factory)
    worker = start_worker(database_url=settings.database_url, data_dir=settings.data_dir, worker_id="w1",
                          max_runs=None, heartbeat_s=BEAT_S, log_path=tmp_path / "w1.log")  # fmt: skip
    try:
        _training(session_factory, run_id, worker)
        paused = _cli(settings, "runs", "pause", str(run_id))
        assert (paused.returncode, paused.stdout) == (0, f"run {run_id}: running, pausing at the next rollout end\n")
        run = _let_go(session_factory, run_id, "paused", worker)
        time.sleep(3)  # the worker polls meanwhile: it does not take the paused run
        assert _run(session_factory, run_id).status == "paused" and worker.alive()

        resumed = _cli(settings, "runs", "resume", str(run_id))
        assert (resumed.returncode, resumed.stdout) == (0, f"run {run_id}: queued\n")
        _training(session_factory, run_id, worker, since=run.env_steps)
        assert f"resumed from checkpoint v{_newest_checkpoint(session_factory, run_id).version}" in worker.output()  # type: ignore[union-attr]

        # Archiving pauses the run: the worker is free at its next rollout end.
        with session_factory() as session:
            set_archived(session, experiment=get_experiment(session, experiment_id), archived=True)
        run = _let_go(session_factory, run_id, "paused", worker)
        assert run.paused_by == "archive"
        time.sleep(3)
        assert _run(session_factory, run_id).status == "paused"
        with session_factory() as session:
            set_archived(session, experiment=get_experiment(session, experiment_id), archived=False)
        _training(session_factory, run_id, worker, since=run.env_steps)

        stopped = _cli(settings, "runs", "stop", str(run_id))
        assert (stopped.returncode, stopped.stdout) == (0, f"run {run_id}: running, stopping at the next rollout end\n")
        run = _let_go(session_factory, run_id, "stopped", worker)
        assert run.finished_at is not None
        again = _cli(settings, "runs", "resume", str(run_id))
        assert (again.returncode, again.stderr) == (2, f"error: run {run_id} is stopped: only a paused run can be resumed\n")
        time.sleep(3)
        assert _run(session_factory, run_id).status == "stopped" and worker.alive()
    finally:
        worker.cleanup()


def test_a_killed_workers_run_reads_queued_once_its_worker_counts_as_dead_not_at_its_lease_end(
    settings: Settings, session_factory: sessionmaker[Session], tmp_path: Path
) -> None:
    """With no live worker to take it over (tests/integration/test_faults.py has one that does),
    the run does not read "running" once its worker is gone: the list itself queues it again."""
    _, run_id = _experiment(session_factory)
    worker = start_worker(database_url=settings.database_url, data_dir=settings.data_dir, worker_id="w1",
                          max_runs=None, heartbeat_s=BEAT_S, log_path=tmp_path / "w1.log")  # fmt: skip
    try:
        _training(session_factory, run_id, worker)
        worker.kill9()
        killed = _run(session_factory, run_id)
        assert killed.status == "running" and killed.lease_expires_at is not None
        last_beat = _seen_at(session_factory, "w1")

        def listed_status() -> str:
            status = _cli(settings, "runs", "list")
            assert status.returncode == 0, status.stderr
            header, row = (line.split("\t") for line in status.stdout.splitlines())
            return dict(zip(header, row))["status"]

        # Once w1 counts as dead (MISSED_BEATS beats after its last), and long before its lease ends.
        wait_for(lambda: listed_status() == "queued", timeout_s=MISSED_BEATS * BEAT_S + 120, interval_s=0.5,
                 what="runs list to show the dead worker's run queued")  # fmt: skip
        assert last_beat + timedelta(seconds=MISSED_BEATS * BEAT_S) <= utcnow() < killed.lease_expires_at
        with session_factory() as session:
            assert service.held_runs(session) == []
    finally:
        worker.cleanup()
