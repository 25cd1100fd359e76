"""Read-only summaries for the researcher's overview page."""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.models import Checkpoint, Experiment, Label, Metric, Participant, Query, QueryStatus, Run


@dataclass(frozen=True)
class RunSummary:
    run: Run
    labels: int
    queue_depth: int
    reward_model_version: int | None
    latest: dict[str, float]  # metric name -> latest value


@dataclass(frozen=True)
class ExperimentSummary:
    experiment: Experiment
    runs: list[RunSummary]
    participants: list[Participant]


def _latest_metrics(session: Session, run_id: int) -> dict[str, float]:
    newest = (
        select(Metric.name, func.max(Metric.id).label("id")).where(Metric.run_id == run_id).group_by(Metric.name)
    ).subquery()
    rows = session.execute(select(Metric.name, Metric.value).join(newest, Metric.id == newest.c.id))
    return {name: value for name, value in rows}


def summarize_run(session: Session, run: Run) -> RunSummary:
    labels = session.scalar(
        select(func.count(Label.id)).where(Label.run_id == run.id, Label.undone_at.is_(None), Label.skipped.is_(False))
    )
    queue = session.scalar(
        select(func.count(Query.id)).where(Query.run_id == run.id, Query.status == QueryStatus.pending.value)
    )
    version = session.scalar(select(func.max(Checkpoint.version)).where(Checkpoint.run_id == run.id))
    return RunSummary(run, labels or 0, queue or 0, version, _latest_metrics(session, run.id))


def list_experiments(session: Session) -> list[ExperimentSummary]:
    experiments = session.scalars(select(Experiment).where(Experiment.archived.is_(False)).order_by(Experiment.id))
    summaries = []
    for experiment in experiments:
        runs = session.scalars(select(Run).where(Run.experiment_id == experiment.id).order_by(Run.id))
        participants = session.scalars(
            select(Participant).where(Participant.experiment_id == experiment.id).order_by(Participant.id)
        )
        summaries.append(
            ExperimentSummary(experiment, [summarize_run(session, r) for r in runs], list(participants))
        )
    return summaries
