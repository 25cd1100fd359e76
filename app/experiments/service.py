"""An experiment's life as the researcher changes it: find, create, edit (until it starts), clone
and archive."""

from __future__ import annotations

import json
from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.conditions import dump_conditions
from app.errors import Conflict, NotFound, nothing_on_refusal
from app.experiments.editable import edit_refusal
from app.experiments.forms import FIELD_LABELS, ExperimentIn
from app.experiments.samples import list_samples
from app.models import Experiment, Participant, ResearcherAccount, Run, RunStatus, SampleVideo
from app.raters import anchors, attention
from app.runs import service as runs

# Fields whose change alters what the trainer does with a run once it has begun.
TRAINING_FIELDS = (
    "env_id", "env_kwargs", "segment_seconds", "segment_steps", "total_steps", "queue_size", "retrain_every",
    "query_selection", "trainer_config", "source_dataset",
)


def get_experiment(session: Session, experiment_id: int) -> Experiment:
    experiment = session.get(Experiment, experiment_id)
    if experiment is None:
        raise NotFound("no such experiment")
    return experiment


def _apply(experiment: Experiment, data: ExperimentIn) -> None:
    experiment.name = data.name
    experiment.env_id = data.env_id
    experiment.env_kwargs = dict(data.env_kwargs)
    experiment.instructions = data.instructions
    experiment.consent_text = data.consent_text
    experiment.conditions = dump_conditions(data.conditions)
    experiment.segment_seconds = data.segment_seconds
    experiment.segment_steps = data.segment_steps  # None: clips are set in seconds
    experiment.trainer_config = dict(data.trainer_config)
    experiment.condition_minutes = data.condition_minutes
    experiment.break_minutes = data.break_minutes
    experiment.practice_queries = data.practice_queries
    experiment.total_steps = data.total_steps
    experiment.queue_size = data.queue_size
    experiment.retrain_every = data.retrain_every
    experiment.query_selection = data.query_selection
    experiment.ground_truth_meaningful = data.ground_truth_meaningful
    experiment.flow = data.flow
    experiment.repeat_share = data.repeat_share
    experiment.repeats_train = data.repeats_train
    experiment.attention_share = data.attention_share
    experiment.attention_min_pass_rate = data.attention_min_pass_rate
    experiment.source_dataset = data.source_dataset


def create_experiment(session: Session, *, data: ExperimentIn, created_by: ResearcherAccount | None = None) -> Experiment:
    """A new experiment from validated form data (commits), noting who created it."""
    experiment = Experiment(created_by_id=created_by.id if created_by is not None else None)
    _apply(experiment, data)
    session.add(experiment)
    session.commit()
    return experiment


def _count(session: Session, model: type, *where: Any) -> int:
    return session.scalar(select(func.count()).select_from(model).where(*where)) or 0


def all_experiments(session: Session) -> list[Experiment]:
    """Every experiment, archived ones included, oldest first."""
    return list(session.scalars(select(Experiment).order_by(Experiment.id)))


@nothing_on_refusal
def update_experiment(session: Session, *, experiment: Experiment, data: ExperimentIn) -> Experiment:
    """Change an experiment that has not started (commits); Conflict once it has.

    Once participants exist, their runs follow the conditions, so those are fixed; once the
    trainer has taken up one of its runs, so are the training settings.
    """
    refusal = edit_refusal(session, experiment)
    if refusal:
        raise Conflict(refusal)
    if _count(session, Participant, Participant.experiment_id == experiment.id) > 0:
        if dump_conditions(data.conditions) != experiment.conditions:
            raise Conflict(
                "This experiment already has participants, each with a trainer run per condition, so its conditions "
                "can no longer change. Clone it to use other conditions."
            )
    touched = _count(
        session, Run, Run.experiment_id == experiment.id, Run.status != RunStatus.waiting.value
    )
    if touched:
        new = data.model_dump()
        changed = [
            FIELD_LABELS[f] for f in TRAINING_FIELDS
            if (getattr(experiment, f) or ({} if f in ("env_kwargs", "trainer_config") else None)) != new[f]
        ]
        if changed:
            raise Conflict(
                f"The trainer has already taken up runs of this experiment, so these can no longer change: "
                f"{', '.join(changed)}. Clone it to change them."
            )
    _apply(experiment, data)
    for run in session.scalars(
        select(Run).where(Run.experiment_id == experiment.id, Run.status == RunStatus.waiting.value)
    ):
        run.total_steps = experiment.total_steps
    session.commit()
    return experiment


_COPIED = (
    "env_id", "env_kwargs", "instructions", "consent_text", "conditions", "segment_seconds", "segment_steps", "total_steps",
    "queue_size", "retrain_every", "query_selection", "flow", "condition_minutes", "break_minutes",
    "practice_queries", "questionnaire_after_condition", "questionnaire_final", "ground_truth_meaningful",
    "trainer_config", "repeat_share", "repeats_train", "attention_share", "attention_min_pass_rate", "source_dataset",
)


def clone_experiment(
    session: Session, *, experiment: Experiment, created_by: ResearcherAccount | None = None
) -> Experiment:
    """A not-started copy of an experiment's configuration and sample videos, without participants
    (commits); the copy is created by ``created_by``."""
    copy = Experiment(
        name=f"Copy of {experiment.name}"[:200], archived=False, started_at=None,
        created_by_id=created_by.id if created_by is not None else None,
    )  # fmt: skip
    for key in _COPIED:
        value = getattr(experiment, key)
        setattr(copy, key, json.loads(json.dumps(value)) if isinstance(value, (dict, list)) else value)
    session.add(copy)
    session.flush()
    for sample in list_samples(session, experiment=experiment):
        session.add(
            SampleVideo(
                experiment_id=copy.id, desired=sample.desired, caption=sample.caption, video=sample.video,
                mime_type=sample.mime_type, segment_id=None,
            )
        )

    anchors.copy_anchors(session, source=experiment, target=copy)
    attention.copy_checks(session, source=experiment, target=copy)
    session.commit()
    return copy


def set_archived(
    session: Session, *, experiment: Experiment, archived: bool, end_conditions: bool = False,
    now: datetime | None = None,
) -> Experiment:
    """Hide an experiment from the overview (or show it again); its data stays (commits).
    Archiving pauses its runs, unarchiving resumes those it paused (app.runs.service). Archiving
    is refused (Conflict, nothing changed) while participants are in a timed condition, unless
    `end_conditions`: those then end now, flagged `archived` (app.runs.service.archive_conditions)."""
    if archived and not experiment.archived:
        runs.archive_conditions(session, experiment=experiment, end_conditions=end_conditions, now=now)
        runs.pause_for_archive(session, experiment=experiment)
    elif not archived and experiment.archived:
        runs.resume_after_archive(session, experiment=experiment)
    experiment.archived = archived
    session.commit()
    return experiment


def list_archived(session: Session) -> list[Experiment]:
    return list(session.scalars(select(Experiment).where(Experiment.archived.is_(True)).order_by(Experiment.id)))
