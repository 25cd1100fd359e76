"""Read-only summaries for the researcher's overview page and the command line's `status`."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.conditions import parse_conditions
from app.experiments.roster import participant_rows
from app.models import Checkpoint, Experiment, Label, Metric, Participant, Query, QueryStatus, Run, RunStatus
from app.participants.capacity import Capacity, capacity
from app.vocabulary import given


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
        select(func.count(Label.id)).where(Label.run_id == run.id, *given())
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


@dataclass(frozen=True)
class StudyStatus:
    """Where a study stands: its participants by stage, its runs by status, its labels so far."""

    experiment: Experiment
    participants: int
    stages: list[tuple[str, int]]  # (stage, participants in it), in the flow's order
    runs: dict[str, int]  # run status -> runs, every status, in RunStatus order
    labels: int  # labels given for real (app.vocabulary.given)
    labels_by_condition: dict[str, int]  # condition name -> labels, in the experiment's order
    capacity: Capacity  # workers alive, this study's runs they train, who labels and who waits


def study_status(session: Session, *, experiment: Experiment, now: datetime) -> StudyStatus:
    """The status of one experiment, counted as the researcher's experiment page counts it."""
    rows = participant_rows(session, experiment=experiment, now=now)
    # "not started" and "consent" are both stage 0; a participant who has not opened the link
    # comes first.
    first_seen: dict[str, tuple[int, bool]] = {}
    stage_counts: Counter[str] = Counter()
    by_condition: dict[str, int] = {c.name: 0 for c in parse_conditions(experiment.conditions)}
    for row in rows:
        key = (row.participant.stage_index, row.stage != "not started")
        first_seen[row.stage] = min(first_seen.get(row.stage, key), key)
        stage_counts[row.stage] += 1
        for condition in row.conditions:
            by_condition[condition.name] = by_condition.get(condition.name, 0) + condition.labels
    counts = dict(
        session.execute(
            select(Run.status, func.count(Run.id)).where(Run.experiment_id == experiment.id).group_by(Run.status)
        ).all()
    )
    runs = {status.value: counts.pop(status.value, 0) for status in RunStatus}
    runs.update(sorted(counts.items()))  # a status this code does not know, should one appear
    return StudyStatus(
        experiment=experiment,
        participants=len(rows),
        stages=[(stage, stage_counts[stage]) for stage in sorted(stage_counts, key=lambda s: first_seen[s])],
        runs=runs,
        labels=sum(by_condition.values()),
        labels_by_condition=by_condition,
        capacity=capacity(session, now=now, experiment_id=experiment.id),
    )
