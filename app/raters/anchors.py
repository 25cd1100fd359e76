"""Class anchors: example clips of each rating class ("this is *very bad*, this is *good*…").

For each rating condition's classes a researcher attaches example clips: a clip the trainer
rendered (its video is copied, as a sample video made from a clip is) or an uploaded MP4. The
participant sees them in the sample-videos stage, and again on the rating page with `?`
(frontend/static/anchors.js), an overlay that keeps the clip on screen and the condition's clock
running (the clock is the server's).

Anchors are part of the study's set-up: changed only until the experiment starts, like sample
videos (app.experiments.editable.edit_refusal), and copied by a clone. The clips may come from any
experiment on the same environment (e.g. a pilot's runs).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session, defer

from app.conditions import RatingCondition, parse_conditions
from app.errors import Conflict, Invalid, NotFound, nothing_on_refusal
from app.experiments.editable import edit_refusal
from app.experiments.uploads import video_problem
from app.models import ClassAnchor, Experiment
from app.raters.attention import clip_of_task
from app.schemas import holds_nul
from app.vocabulary import RATING, condition_name

MAX_PER_CLASS = 5


@dataclass(frozen=True)
class AnchorClass:
    index: int
    label: str  # the class's label, e.g. "very bad"
    anchors: list[ClassAnchor]


@dataclass(frozen=True)
class AnchorGroup:
    """One rating condition's classes, each with its anchors (maybe none)."""

    condition: str  # e.g. "rating-4"
    classes: list[AnchorClass]

    @property
    def any(self) -> bool:
        return any(c.anchors for c in self.classes)


def _rating_condition(experiment: Experiment, name: str) -> RatingCondition:
    for condition in parse_conditions(experiment.conditions):
        if condition.name == name and isinstance(condition, RatingCondition):
            return condition
    names = ", ".join(c.name for c in parse_conditions(experiment.conditions) if isinstance(c, RatingCondition))
    raise Invalid(f"anchors are for a rating condition's classes; this experiment's: {names or 'none'}")


def _check(session: Session, experiment: Experiment, condition: str, class_index: int, caption: str) -> None:
    refusal = edit_refusal(session, experiment)
    if refusal:
        raise Conflict(refusal)
    rating = _rating_condition(experiment, condition)
    if not 0 <= class_index < rating.n_classes:
        raise Invalid(f"the class must be one of {condition}'s {rating.n_classes} classes")
    if holds_nul(caption):
        raise Invalid("the caption must not hold a NUL character (\\0), which cannot be stored")
    held = session.scalars(
        select(ClassAnchor.id).where(
            ClassAnchor.experiment_id == experiment.id, ClassAnchor.condition == condition,
            ClassAnchor.class_index == class_index,
        )
    ).all()  # fmt: skip
    if len(held) >= MAX_PER_CLASS:
        raise Invalid(f"a class has at most {MAX_PER_CLASS} anchors: remove one first")


@nothing_on_refusal
def add_anchor(
    session: Session, *, experiment: Experiment, condition: str, class_index: int, video: bytes, caption: str,
    now: datetime,
) -> ClassAnchor:
    """An uploaded MP4 as an anchor of one class (commits); Invalid unless it is an MP4 within the
    sample videos' size limit."""
    _check(session, experiment, condition, class_index, caption)
    problem = video_problem(video)
    if problem:
        raise Invalid(problem)
    anchor = ClassAnchor(
        experiment_id=experiment.id, condition=condition, class_index=class_index, caption=caption.strip()[:500],
        video=video, mime_type="video/mp4", created_at=now,
    )  # fmt: skip
    session.add(anchor)
    session.commit()
    return anchor


@nothing_on_refusal
def add_anchor_from_clip(
    session: Session, *, experiment: Experiment, condition: str, class_index: int, clip_id: int, caption: str,
    now: datetime,
) -> ClassAnchor:
    """A clip the trainer rendered (of a run on this experiment's environment) as an anchor (commits)."""
    _check(session, experiment, condition, class_index, caption)
    clip = clip_of_task(session, experiment, clip_id)
    anchor = ClassAnchor(
        experiment_id=experiment.id, condition=condition, class_index=class_index, caption=caption.strip()[:500],
        video=clip.video, mime_type=clip.mime_type, clip_id=clip.id, created_at=now,
    )  # fmt: skip
    session.add(anchor)
    session.commit()
    return anchor


def list_anchors(session: Session, *, experiment_id: int) -> list[ClassAnchor]:
    return list(
        session.scalars(
            select(ClassAnchor)
            .options(defer(ClassAnchor.video))  # the pages stream each by its URL
            .where(ClassAnchor.experiment_id == experiment_id)
            .order_by(ClassAnchor.condition, ClassAnchor.class_index, ClassAnchor.id)
        )
    )


@nothing_on_refusal
def delete_anchor(session: Session, *, experiment: Experiment, anchor_id: int) -> None:
    refusal = edit_refusal(session, experiment)
    if refusal:
        raise Conflict(refusal)
    anchor = session.get(ClassAnchor, anchor_id)
    if anchor is None or anchor.experiment_id != experiment.id:
        raise NotFound("no such anchor")
    session.delete(anchor)
    session.commit()


def copy_anchors(session: Session, *, source: Experiment, target: Experiment) -> None:
    """A clone's anchors (flushes; the caller commits)."""
    for anchor in session.scalars(select(ClassAnchor).where(ClassAnchor.experiment_id == source.id)):
        session.add(
            ClassAnchor(
                experiment_id=target.id, condition=anchor.condition, class_index=anchor.class_index,
                caption=anchor.caption, video=anchor.video, mime_type=anchor.mime_type, clip_id=anchor.clip_id,
            )
        )
    session.flush()


def groups(session: Session, *, experiment: Experiment, condition: str | None = None) -> list[AnchorGroup]:
    """Each rating condition of the experiment (or the one named) with its classes and anchors."""
    anchors = list_anchors(session, experiment_id=experiment.id)
    out = []
    for c in parse_conditions(experiment.conditions):
        if not isinstance(c, RatingCondition) or (condition is not None and c.name != condition):
            continue
        classes = [
            AnchorClass(i, label, [a for a in anchors if a.condition == c.name and a.class_index == i])
            for i, label in enumerate(c.class_labels)
        ]
        out.append(AnchorGroup(c.name, classes))
    return out


def for_samples(session: Session, *, experiment: Experiment) -> list[AnchorGroup]:
    """What the sample-videos stage shows: each rating condition that has anchors."""
    return [g for g in groups(session, experiment=experiment) if g.any]


def for_condition(session: Session, *, experiment: Experiment, kind: str, n_classes: int) -> AnchorGroup | None:
    """What the rating page's `?` shows: the condition's anchors; None without any (or for preference)."""
    if kind != RATING:
        return None
    found = groups(session, experiment=experiment, condition=condition_name(kind, n_classes))
    return found[0] if found and found[0].any else None
