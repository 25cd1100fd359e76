"""Attention checks: clips with a known answer, shown now and then among a participant's queries,
and who passes them (docs/crowd-studies.md).

A researcher marks a clip the trainer rendered as "must be rated in class k" (for one rating
condition), or a pair of clips as "this one must be preferred" (for the preference condition).
With an experiment's `attention_share` above 0, that share of each participant's queries in a
condition are *checks*: when serving the next query the web app makes one from a check of that
condition (the one this participant has seen least; a pair in random order). A check looks
like any other query. Never two in a row, never in the practice round.

Its label is marked `attention_check` and app.vocabulary keeps it apart: it never trains the
reward model and is not a label given (counter, dashboard, export, trainer). It *passes* when
it gives the known answer (`passes`); a skip, "equally good" or "can't tell" does not. With
the experiment's `attention_min_pass_rate` set, a participant who answered checks and passed
fewer than that share *failed* them: their last page shows the enrolment link's
failed-check code (app.enrolment.service.completion).

Checks are part of the study's set-up: added and removed only until the experiment starts, like
sample videos, and copied by a clone. The clips may come from any experiment on the same
environment (e.g. a pilot's runs).
"""

from __future__ import annotations

import random
from collections import defaultdict
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.conditions import RatingCondition, parse_conditions
from app.errors import Conflict, Invalid, NotFound, nothing_on_refusal
from app.experiments.editable import edit_refusal
from app.models import AttentionCheck, Clip, Experiment, Label, Participant, Query, QueryStatus, Run, Segment
from app.raters.repeats import last_answered_query
from app.vocabulary import PREFERENCE, RATING, answered, attention_answers, condition_name

MAX_ATTENTION_SHARE = 0.5  # above this, two checks in a row could not be avoided
_rng = random.SystemRandom()


# --- the researcher's side -----------------------------------------------------------------------


def _refuse_once_started(session: Session, experiment: Experiment) -> None:
    refusal = edit_refusal(session, experiment)
    if refusal:
        raise Conflict(refusal)


def clip_of_task(session: Session, experiment: Experiment, clip_id: int) -> Clip:
    """A stored clip of a run on this experiment's environment, or NotFound / Invalid."""
    row = session.execute(
        select(Clip, Experiment.env_id, Experiment.env_kwargs)
        .join(Segment, Segment.id == Clip.segment_id)
        .join(Run, Run.id == Segment.run_id)
        .join(Experiment, Experiment.id == Run.experiment_id)
        .where(Clip.id == clip_id)
    ).first()
    if row is None:
        raise NotFound(f"there is no clip {clip_id}")
    clip, env_id, env_kwargs = row
    if env_id != experiment.env_id or (env_kwargs or {}) != (experiment.env_kwargs or {}):
        raise Invalid(f"clip {clip_id} shows another task ({env_id}); pick a clip of {experiment.env_id}")
    return clip  # type: ignore[no-any-return]


def condition_of(experiment: Experiment, name: str) -> RatingCondition | None:
    """The experiment's condition of this name (None for preference); Invalid if it has none."""
    for condition in parse_conditions(experiment.conditions):
        if condition.name == name:
            return condition if isinstance(condition, RatingCondition) else None
    names = ", ".join(c.name for c in parse_conditions(experiment.conditions))
    raise Invalid(f"this experiment has no condition {name!r}; its conditions: {names}")


@nothing_on_refusal
def add_rating_check(
    session: Session, *, experiment: Experiment, condition: str, clip_id: int, expected_class: int, now: datetime
) -> AttentionCheck:
    """Mark a clip as "must be rated in class `expected_class`" in a rating condition (commits)."""
    _refuse_once_started(session, experiment)
    rating = condition_of(experiment, condition)
    if rating is None:
        raise Invalid(f"{condition} is not a rating condition: a preference check is a pair of clips")
    if not 0 <= expected_class < rating.n_classes:
        raise Invalid(f"the class must be one of {condition}'s {rating.n_classes} classes")
    clip_of_task(session, experiment, clip_id)
    check = AttentionCheck(
        experiment_id=experiment.id, condition=condition, clip_id=clip_id, expected_class=expected_class,
        created_at=now,
    )
    session.add(check)
    session.commit()
    return check


@nothing_on_refusal
def add_preference_check(
    session: Session, *, experiment: Experiment, preferred_clip_id: int, other_clip_id: int, now: datetime
) -> AttentionCheck:
    """Mark a pair of clips: `preferred_clip_id` must be preferred to `other_clip_id` (commits)."""
    _refuse_once_started(session, experiment)
    condition_of(experiment, PREFERENCE)  # Invalid without a preference condition
    if preferred_clip_id == other_clip_id:
        raise Invalid("a preference check needs two different clips")
    clip_of_task(session, experiment, preferred_clip_id)
    clip_of_task(session, experiment, other_clip_id)
    check = AttentionCheck(
        experiment_id=experiment.id, condition=PREFERENCE, clip_id=preferred_clip_id, other_clip_id=other_clip_id,
        created_at=now,
    )
    session.add(check)
    session.commit()
    return check


def list_checks(session: Session, *, experiment_id: int) -> list[AttentionCheck]:
    return list(
        session.scalars(
            select(AttentionCheck)
            .where(AttentionCheck.experiment_id == experiment_id)
            .order_by(AttentionCheck.condition, AttentionCheck.id)
        )
    )


@dataclass(frozen=True)
class CheckRow:
    """A check as the experiment page lists it, with its known answer in words."""

    check: AttentionCheck
    answer: str


def check_rows(session: Session, *, experiment: Experiment) -> list[CheckRow]:
    labels = {c.name: c.class_labels for c in parse_conditions(experiment.conditions) if isinstance(c, RatingCondition)}
    rows = []
    for check in list_checks(session, experiment_id=experiment.id):
        if check.other_clip_id is not None:
            answer = f"clip {check.clip_id} must be preferred to clip {check.other_clip_id}"
        else:
            names = labels.get(check.condition, ())
            index = check.expected_class or 0
            label = names[index] if index < len(names) else f"class {index + 1}"
            answer = f"clip {check.clip_id} must be rated “{label}”"
        rows.append(CheckRow(check, answer))
    return rows


@nothing_on_refusal
def delete_check(session: Session, *, experiment: Experiment, check_id: int) -> None:
    """Remove a check (commits); only before the experiment starts, when no query holds it."""
    _refuse_once_started(session, experiment)
    check = session.get(AttentionCheck, check_id)
    if check is None or check.experiment_id != experiment.id:
        raise NotFound("no such attention check")
    if session.scalar(select(Query.id).where(Query.attention_check_id == check.id).limit(1)) is not None:
        raise Conflict("this check was shown to a participant, so it is kept")
    session.delete(check)
    session.commit()


def copy_checks(session: Session, *, source: Experiment, target: Experiment) -> None:
    """A clone's checks: the same clips and answers (flushes; the caller commits)."""
    for check in list_checks(session, experiment_id=source.id):
        session.add(
            AttentionCheck(
                experiment_id=target.id, condition=check.condition, clip_id=check.clip_id,
                other_clip_id=check.other_clip_id, expected_class=check.expected_class,
            )
        )
    session.flush()


# --- serving checks --------------------------------------------------------------------------------


def make_check(
    session: Session,
    *,
    experiment: Experiment,
    participant: Participant,
    run: Run,
    previous: Query | None,
    serve_order: int,
    shown_at: datetime | None,
    rng: random.Random | None = None,
) -> Query | None:
    """The next query to serve, as an attention check, if one is due; else None (flushes).

    `previous` is the query served just before this one (None: none is waiting, and the
    participant's last answer says which came last). A check is due when the checks so far, plus
    this one, stay within `attention_share` of the participant's queries in this condition.
    """
    share = experiment.attention_share or 0.0
    if share <= 0:
        return None
    name = condition_name(run.feedback_kind, run.n_classes)
    checks = list(
        session.scalars(
            select(AttentionCheck).where(AttentionCheck.experiment_id == experiment.id, AttentionCheck.condition == name)
        )
    )
    if not checks:
        return None
    if previous is None:
        previous = last_answered_query(session, participant=participant, run=run)
    if previous is not None and previous.attention_check_id is not None:
        return None  # never two in a row
    shown = dict(
        session.execute(
            select(Query.attention_check_id, func.count(Query.id))
            .where(
                Query.participant_id == participant.id, Query.run_id == run.id, Query.attention_check_id.is_not(None)
            )
            .group_by(Query.attention_check_id)
        ).all()
    )
    n_checks = sum(shown.values())
    ordinary = session.scalar(
        select(func.count(Label.id)).where(Label.participant_id == participant.id, Label.run_id == run.id, *answered())
    ) or 0
    if n_checks + 1 > share * (ordinary + n_checks + 1) + 1e-9:  # (the epsilon: 0.1 * 10 is 1, not less)
        return None
    least = min(shown.get(c.id, 0) for c in checks)
    check = (rng or _rng).choice([c for c in checks if shown.get(c.id, 0) == least])
    clips = [check.clip_id] if check.other_clip_id is None else [check.clip_id, check.other_clip_id]
    if len(clips) == 2 and (rng or _rng).random() < 0.5:
        clips.reverse()  # the one to prefer on either side
    query = Query(
        run_id=run.id, kind=run.feedback_kind, clip_a_id=clips[0], clip_b_id=clips[1] if len(clips) == 2 else None,
        score=None, status=QueryStatus.served.value, participant_id=participant.id, serve_order=serve_order,
        shown_at=shown_at, attention_check_id=check.id,
    )  # fmt: skip
    session.add(query)
    session.flush()
    return query


# --- passing them ----------------------------------------------------------------------------------


def passes(
    *, kind: str, expected_class: int | None, preferred_clip_id: int, clip_a_id: int, clip_b_id: int | None,
    rating: int | None, preference: float | None, skipped: bool, cant_tell: bool,
) -> bool:
    """The one rule for whether an answer to a check gives its known answer."""
    if skipped or cant_tell:
        return False
    if kind == RATING:
        return rating is not None and rating == expected_class
    if preference == 0:
        return clip_a_id == preferred_clip_id
    if preference == 1:
        return clip_b_id == preferred_clip_id
    return False  # "equally good": the check says one is better


@dataclass(frozen=True)
class AttentionResult:
    """One participant's attention checks, over all their conditions."""

    participant_id: int
    participant_code: str
    answered: int  # checks answered (skips included), undone ones not
    passed: int
    threshold: float | None  # the experiment's attention_min_pass_rate

    @property
    def pass_rate(self) -> float | None:
        return self.passed / self.answered if self.answered else None

    @property
    def failed(self) -> bool:
        """Below the threshold. Nobody fails without a threshold, or before answering a check."""
        rate = self.pass_rate
        return self.threshold is not None and rate is not None and rate < self.threshold - 1e-9


def results(session: Session, *, experiment: Experiment, participant_id: int | None = None) -> list[AttentionResult]:
    """Per participant of the experiment (or one of them): checks answered and passed."""
    where = [Participant.experiment_id == experiment.id]
    if participant_id is not None:
        where.append(Participant.id == participant_id)
    counts: dict[int, list[int]] = defaultdict(lambda: [0, 0])
    rows = session.execute(
        select(
            Label.participant_id, Query.kind, AttentionCheck.expected_class, AttentionCheck.clip_id, Query.clip_a_id,
            Query.clip_b_id, Label.rating, Label.preference, Label.skipped, Label.cant_tell,
        )
        .join(Query, Query.id == Label.query_id)
        .join(AttentionCheck, AttentionCheck.id == Query.attention_check_id)
        .join(Participant, Participant.id == Label.participant_id)
        .where(*where, *attention_answers())
    )  # fmt: skip
    for pid, kind, expected, preferred, clip_a, clip_b, rating, preference, skipped, cant_tell in rows:
        counts[pid][0] += 1
        counts[pid][1] += passes(
            kind=kind, expected_class=expected, preferred_clip_id=preferred, clip_a_id=clip_a, clip_b_id=clip_b,
            rating=rating, preference=preference, skipped=skipped, cant_tell=cant_tell,
        )
    threshold = experiment.attention_min_pass_rate
    return [
        AttentionResult(pid, code, counts[pid][0], counts[pid][1], threshold)
        for pid, code in session.execute(select(Participant.id, Participant.code).where(*where).order_by(Participant.id))
    ]


def result_for(session: Session, *, participant: Participant) -> AttentionResult:
    return results(session, experiment=participant.experiment, participant_id=participant.id)[0]


def label_passed(session: Session, *, label_ids: list[int]) -> dict[int, bool]:
    """For the export: whether each of these check labels passed (`passes`)."""
    if not label_ids:
        return {}
    rows = session.execute(
        select(
            Label.id, Query.kind, AttentionCheck.expected_class, AttentionCheck.clip_id, Query.clip_a_id,
            Query.clip_b_id, Label.rating, Label.preference, Label.skipped, Label.cant_tell,
        )
        .join(Query, Query.id == Label.query_id)
        .join(AttentionCheck, AttentionCheck.id == Query.attention_check_id)
        .where(Label.id.in_(label_ids))
    )  # fmt: skip
    return {
        label_id: passes(
            kind=kind, expected_class=expected, preferred_clip_id=preferred, clip_a_id=clip_a, clip_b_id=clip_b,
            rating=rating, preference=preference, skipped=skipped, cant_tell=cant_tell,
        )
        for label_id, kind, expected, preferred, clip_a, clip_b, rating, preference, skipped, cant_tell in rows
    }
