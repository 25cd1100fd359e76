"""Experiments, runs, participants and their assignments; the demo set-up."""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.models import Assignment, Experiment, Participant, Run, RunStatus, utcnow
from app.vocabulary import DEFAULT_SEGMENT_SECONDS

DEMO_NAME = "Demo: HalfCheetah, 4 rating classes"
# Short codes avoid characters people confuse when reading them out (0/O, 1/I/L).
_CODE_ALPHABET = "ABCDEFGHJKMNPQRSTUVWXYZ23456789"


def new_token() -> str:
    """An unguessable participant token: 32 random bytes (256 bits), URL-safe."""
    return secrets.token_urlsafe(32)


def new_code() -> str:
    return "".join(secrets.choice(_CODE_ALPHABET) for _ in range(8))


def create_run(
    session: Session, *, experiment: Experiment, condition: RatingCondition | PreferenceCondition, seed: int = 0
) -> Run:
    run = Run(
        experiment_id=experiment.id,
        feedback_kind=condition.kind,
        n_classes=condition.n_classes if isinstance(condition, RatingCondition) else None,
        class_labels=list(condition.class_labels) if isinstance(condition, RatingCondition) else [],
        status=RunStatus.queued.value,
        total_steps=experiment.total_steps,
        seed=seed,
    )
    session.add(run)
    session.flush()
    return run


def create_participant(session: Session, *, experiment: Experiment) -> Participant:
    participant = Participant(token=new_token(), code=new_code(), experiment_id=experiment.id)
    session.add(participant)
    session.flush()
    return participant


def assign(
    session: Session,
    *,
    participant: Participant,
    run: Run,
    position: int,
    started_at: datetime | None = None,
    ends_at: datetime | None = None,
) -> Assignment:
    assignment = Assignment(
        participant_id=participant.id, run_id=run.id, position=position, started_at=started_at, ends_at=ends_at
    )
    session.add(assignment)
    session.flush()
    return assignment


@dataclass(frozen=True)
class Demo:
    experiment: Experiment
    run: Run
    participant: Participant


def ensure_demo(session: Session) -> Demo:
    """The demo experiment (HalfCheetah-v5, rating, 4 classes), one run, one untimed participant.

    Created on first start; later starts return the same rows, so the printed link stays valid.
    """
    experiment = session.scalar(select(Experiment).where(Experiment.name == DEMO_NAME))
    if experiment is None:
        experiment = Experiment(
            name=DEMO_NAME,
            env_id="HalfCheetah-v5",
            env_kwargs={},
            instructions="Rate how well the cheetah runs forward: fast and upright is very good.",
            flow="open",
            conditions=dump_conditions([RatingCondition(n_classes=4)]),
            segment_seconds=DEFAULT_SEGMENT_SECONDS,
            total_steps=4_000_000,
            ground_truth_meaningful=True,
        )
        session.add(experiment)
        session.flush()
    run = session.scalar(select(Run).where(Run.experiment_id == experiment.id).order_by(Run.id).limit(1))
    if run is None:
        run = create_run(session, experiment=experiment, condition=RatingCondition(n_classes=4))
    participant = session.scalar(
        select(Participant).where(Participant.experiment_id == experiment.id).order_by(Participant.id).limit(1)
    )
    if participant is None:
        participant = create_participant(session, experiment=experiment)
        assign(session, participant=participant, run=run, position=0, started_at=utcnow())
    session.commit()
    return Demo(experiment=experiment, run=run, participant=participant)

