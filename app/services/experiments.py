"""Experiments, runs and participants: creating them and the demo set-up."""

from __future__ import annotations

import secrets
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import Experiment, Participant, Run, RunStatus

DEMO_NAME = "Demo: HalfCheetah, 4 rating classes"
DEMO_CLASSES = ["very bad", "bad", "good", "very good"]


def new_token() -> str:
    """An unguessable participant token: 32 random bytes (256 bits), URL-safe."""
    return secrets.token_urlsafe(32)


def create_run(session: Session, *, experiment: Experiment, seed: int = 0) -> Run:
    run = Run(
        experiment_id=experiment.id,
        status=RunStatus.queued.value,
        total_steps=experiment.total_steps,
        seed=seed,
    )
    session.add(run)
    session.flush()
    return run


def create_participant(session: Session, *, experiment: Experiment, run: Run | None) -> Participant:
    participant = Participant(
        token=new_token(), experiment_id=experiment.id, run_id=run.id if run is not None else None
    )
    session.add(participant)
    session.flush()
    return participant


@dataclass(frozen=True)
class Demo:
    experiment: Experiment
    run: Run
    participant: Participant


def ensure_demo(session: Session) -> Demo:
    """The demo experiment (HalfCheetah-v5, rating, 4 classes) with one run and one participant.

    Created on first start; later starts return the same rows, so the printed link stays valid.
    """
    experiment = session.scalar(select(Experiment).where(Experiment.name == DEMO_NAME))
    if experiment is None:
        experiment = Experiment(
            name=DEMO_NAME,
            env_id="HalfCheetah-v5",
            env_kwargs={},
            feedback_kind="rating",
            n_classes=len(DEMO_CLASSES),
            class_labels=DEMO_CLASSES,
            segment_seconds=1.5,
            total_steps=4_000_000,
            queue_size=10,
            retrain_every=10,
            ground_truth_meaningful=True,
        )
        session.add(experiment)
        session.flush()
    run = session.scalar(select(Run).where(Run.experiment_id == experiment.id).order_by(Run.id).limit(1))
    if run is None:
        run = create_run(session, experiment=experiment)
    participant = session.scalar(
        select(Participant).where(Participant.experiment_id == experiment.id).order_by(Participant.id).limit(1)
    )
    if participant is None:
        participant = create_participant(session, experiment=experiment, run=run)
    session.commit()
    return Demo(experiment=experiment, run=run, participant=participant)
