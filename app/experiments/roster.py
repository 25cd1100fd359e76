"""The participant table of the researcher's experiment page, its API and the CLI: each
participant's condition order, stage, labels per condition and time left."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import Assignment, Experiment, Label, Participant, Run
from app.vocabulary import (
    ConditionState,
    active_time,
    answered,
    condition_name,
    count_given,
    count_skips,
    current_end,
)


@dataclass(frozen=True)
class ConditionProgress:
    name: str  # e.g. "rating-2", "preference"
    run_id: int
    run_status: str
    labels: int  # given for real (app.vocabulary.given)
    skipped: int
    started_at: datetime | None
    ends_at: datetime | None
    finished_at: datetime | None
    state: ConditionState


@dataclass(frozen=True)
class ParticipantRow:
    participant: Participant
    stage: str
    conditions: list[ConditionProgress]  # in this participant's order
    seconds_left: float | None  # of the condition running now, if timed

    @property
    def order(self) -> str:
        return " → ".join(c.name for c in self.conditions)

    @property
    def labels_by_condition(self) -> dict[str, int]:
        return {c.name: c.labels for c in self.conditions}


def _stage_name(experiment: Experiment, participant: Participant, n_conditions: int, names: list[str]) -> str:
    try:
        from app.participants import flow
    except ImportError:  # the flow service is optional here
        return f"stage {participant.stage_index}"
    stages = flow.stages_for(experiment, n_conditions)
    if participant.stage_index >= len(stages):
        return f"stage {participant.stage_index}"
    stage = stages[participant.stage_index]
    kind = str(getattr(stage, "kind", stage))
    position = getattr(stage, "position", None)
    if kind in ("consent", "samples") and participant.stage_started_at is None:
        return "not started"
    if position is not None and position < len(names):
        return f"{kind} {position + 1} ({names[position]})"
    if kind == "questionnaire":
        return "final questionnaire"
    return kind


def participant_rows(session: Session, *, experiment: Experiment, now: datetime) -> list[ParticipantRow]:
    """One row per participant: code, order, stage, labels per condition, time left."""
    participants = list(
        session.scalars(select(Participant).where(Participant.experiment_id == experiment.id).order_by(Participant.id))
    )
    label_counts: dict[tuple[int, int], tuple[int, int]] = {
        (pid, rid): (int(labels), int(skips))
        for pid, rid, labels, skips in session.execute(
            select(Label.participant_id, Label.run_id, count_given(), count_skips())
            .join(Participant, Participant.id == Label.participant_id)
            .where(Participant.experiment_id == experiment.id, *answered())
            .group_by(Label.participant_id, Label.run_id)
        )
    }
    assignments: dict[int, list[tuple[Assignment, Run]]] = {}
    for assignment, run in session.execute(
        select(Assignment, Run)
        .join(Run, Run.id == Assignment.run_id)
        .join(Participant, Participant.id == Assignment.participant_id)
        .where(Participant.experiment_id == experiment.id)
        .order_by(Assignment.participant_id, Assignment.position)
    ):
        assignments.setdefault(assignment.participant_id, []).append((assignment, run))
    rows = []
    for participant in participants:
        progress = []
        seconds_left = None
        for assignment, run in assignments.get(participant.id, []):
            labels, skips = label_counts.get((participant.id, run.id), (0, 0))
            active = active_time(
                started_at=assignment.started_at, ends_at=assignment.ends_at, finished_at=assignment.finished_at,
                now=now, paused_s=assignment.paused_s or 0.0, paused_since=assignment.paused_since,
            )
            progress.append(
                ConditionProgress(
                    name=condition_name(run.feedback_kind, run.n_classes), run_id=run.id, run_status=run.status,
                    labels=labels, skipped=skips, started_at=assignment.started_at,
                    ends_at=assignment.ends_at, finished_at=assignment.finished_at, state=active.state,
                )
            )
            end = current_end(assignment.ends_at, assignment.paused_since, now)
            if active.state is ConditionState.labelling and end is not None:
                seconds_left = (end - now).total_seconds()
        names = [c.name for c in progress]
        stage = _stage_name(experiment, participant, len(progress), names)
        rows.append(ParticipantRow(participant, stage, progress, seconds_left))
    return rows


def format_seconds(seconds: float | None) -> str:
    if seconds is None:
        return "–"
    return str(timedelta(seconds=int(seconds)))[-5:] if seconds < 3600 else str(timedelta(seconds=int(seconds)))
