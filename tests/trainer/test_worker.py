"""The worker stops cleanly, checkpoints, and another worker resumes the run where it stopped."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition, dump_conditions
from app.models import Checkpoint, Experiment, Metric, Run
from app.settings import Settings
from app.services.experiments import create_run
from trainer import store
from trainer.rl.segments import load_pool
from trainer.worker import train_run

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]


def make_run(session_factory: sessionmaker[Session], total_steps: int) -> int:
    with session_factory() as session:
        condition = RatingCondition(n_classes=2)
        experiment = Experiment(
            name="resume", env_id="HalfCheetah-v5", flow="open", conditions=dump_conditions([condition]),
            total_steps=total_steps, queue_size=2,
            trainer_config={"ppo": {"n_steps": 512, "batch_size": 128, "n_epochs": 1}},
        )
        session.add(experiment)
        session.flush()
        run = create_run(session, experiment=experiment, condition=condition)
        session.commit()
        return run.id


def test_a_stopped_run_resumes_from_its_checkpoint(settings: Settings, session_factory: sessionmaker[Session]) -> None:
    run_id = make_run(session_factory, total_steps=5120)
    stop = threading.Event()
    with session_factory() as session:
        assert store.claim_run(session, worker_id="a", lease_s=60).id == run_id
    first = threading.Thread(
        target=train_run,
        kwargs=dict(session_factory=session_factory, run_id=run_id, worker_id="a", data_dir=settings.data_dir, stop=stop),
    )
    first.start()
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        with session_factory() as session:
            if session.get(Run, run_id).env_steps >= 1536:
                break
        time.sleep(0.2)
    stop.set()
    first.join(120)
    assert not first.is_alive()

    with session_factory() as session:
        run = session.get(Run, run_id)
        checkpoint = store.latest_checkpoint(session, run_id=run_id)
        assert run.status == "queued" and run.worker_id is None
        assert checkpoint is not None and checkpoint.env_steps == run.env_steps
        stopped_at = run.env_steps
    assert 1536 <= stopped_at < 5120
    assert len(load_pool(Path(checkpoint.path) / "pool.npz")) > 0

    with session_factory() as session:
        assert store.claim_run(session, worker_id="b", lease_s=60).id == run_id
    status = train_run(session_factory=session_factory, run_id=run_id, worker_id="b", data_dir=settings.data_dir,
                       stop=threading.Event())
    assert status.value == "done"
    with session_factory() as session:
        steps = session.scalars(
            select(Metric.step).where(Metric.run_id == run_id, Metric.name == "env_steps").order_by(Metric.id)
        ).all()
        versions = session.scalars(select(Checkpoint.version).where(Checkpoint.run_id == run_id)).all()
        assert session.get(Run, run_id).env_steps >= 5120  # whole rollouts: a stop mid-rollout shifts them
    resumed = [step for step in steps if step > stopped_at]
    # The second worker went on from the checkpoint: no step count went backwards.
    assert resumed and resumed[0] == stopped_at + 512
    assert steps == sorted(steps)
    assert versions == sorted(set(versions))
