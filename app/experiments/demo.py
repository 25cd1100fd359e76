"""The demo set-up: an experiment, one run and one untimed participant, made on the first start."""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.conditions import RatingCondition, dump_conditions
from app.experiments.records import assign, create_participant, create_run
from app.models import Experiment, Participant, Run, utcnow
from app.vocabulary import DEFAULT_SEGMENT_SECONDS

DEMO_NAME = "Demo: HalfCheetah, 4 rating classes"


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
