"""The rows a study is made of, as they are created: an experiment's runs, its participants (each
with an unguessable token and a short code), and the assignment of a run to a participant."""

from __future__ import annotations

import secrets
from datetime import datetime

from sqlalchemy.orm import Session

from app.conditions import PreferenceCondition, RatingCondition
from app.models import Assignment, Experiment, Participant, Run, RunStatus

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
