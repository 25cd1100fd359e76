"""Adding participants in a balanced design: each new one, added by hand or self-enrolled, gets one
of the least-used condition orders, and a waiting run and an assignment per condition."""

from __future__ import annotations

import itertools
import random
from collections import Counter
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.conditions import AnyCondition, RatingCondition, parse_conditions
from app.errors import Conflict, Invalid, nothing_on_refusal
from app.experiments.records import assign, create_participant, create_run
from app.models import Assignment, Experiment, Participant, Run, RunStatus

MAX_PARTICIPANTS_AT_ONCE = 500


def _condition_key(kind: str, n_classes: int | None, class_labels: list[str] | tuple[str, ...]) -> tuple[Any, ...]:
    return (kind, n_classes, tuple(class_labels))


def _key_of_condition(c: AnyCondition) -> tuple[Any, ...]:
    if isinstance(c, RatingCondition):
        return _condition_key(c.kind, c.n_classes, c.class_labels)
    return _condition_key(c.kind, None, ())


def _key_of_run(run: Run) -> tuple[Any, ...]:
    return _condition_key(run.feedback_kind, run.n_classes, run.class_labels or [])


def order_counts(session: Session, *, experiment: Experiment) -> Counter[tuple[int, ...]]:
    """How many of the experiment's participants who take part have each condition order (tuples
    of condition indices). Who declined consent or was turned away takes no part: their orders
    go to the next arrivals."""
    conditions = parse_conditions(experiment.conditions)
    index = {_key_of_condition(c): i for i, c in enumerate(conditions)}
    rows = session.execute(
        select(Assignment.participant_id, Assignment.position, Run)
        .join(Run, Run.id == Assignment.run_id)
        .join(Participant, Participant.id == Assignment.participant_id)
        .where(
            Participant.experiment_id == experiment.id, Participant.declined_at.is_(None),
            Participant.turned_away_at.is_(None),
        )
        .order_by(Assignment.participant_id, Assignment.position)
    )
    orders: dict[int, list[int | None]] = {}
    for participant_id, _position, run in rows:
        orders.setdefault(participant_id, []).append(index.get(_key_of_run(run)))
    counts: Counter[tuple[int, ...]] = Counter()
    for order in orders.values():
        if None not in order and len(order) == len(conditions):
            counts[tuple(o for o in order if o is not None)] += 1
    return counts


@nothing_on_refusal
def add_participants(
    session: Session, *, experiment: Experiment, n: int, rng: random.Random
) -> list[Participant]:
    """Add ``n`` participants, each with one waiting run and one assignment per condition (commits).

    Condition orders are balanced over all the experiment's participants: each new one gets one
    of the least-used orders, chosen at random among them (with 2 conditions, half rating-first).
    Runs stay ``waiting`` until the participant starts, so the trainer does not train them early.
    """
    if not 1 <= n <= MAX_PARTICIPANTS_AT_ONCE:
        raise Invalid(f"add between 1 and {MAX_PARTICIPANTS_AT_ONCE} participants at once")
    conditions = _conditions_to_add(experiment)
    _lock_orders(session, experiment)
    counts = order_counts(session, experiment=experiment)
    added = [
        _add_with_next_order(session, experiment=experiment, conditions=conditions, counts=counts, rng=rng)
        for _ in range(n)
    ]
    session.commit()
    return added


def add_balanced_participant(
    session: Session, *, experiment: Experiment, rng: random.Random, external_id: str | None = None,
    url_params: dict[str, str] | None = None,
) -> Participant:
    """One participant with the balanced design's next condition order, as `add_participants`
    gives it, and the recruiting platform's id and URL parameters (self-enrolment). Flushes and
    does not commit: a taken external id is an IntegrityError for the caller to settle."""
    conditions = _conditions_to_add(experiment)
    _lock_orders(session, experiment)
    counts = order_counts(session, experiment=experiment)
    participant = _add_with_next_order(session, experiment=experiment, conditions=conditions, counts=counts, rng=rng)
    if external_id is not None:
        participant.external_id = external_id
        participant.url_params = dict(url_params or {})
        session.flush()
    return participant


def _lock_orders(session: Session, experiment: Experiment) -> None:
    """Take the experiment's row lock until commit (PostgreSQL; SQLite has one writer at a time),
    so that arrivals at the same moment count each other's orders, one after another."""
    session.execute(select(Experiment.id).where(Experiment.id == experiment.id).with_for_update())


def _conditions_to_add(experiment: Experiment) -> list[AnyCondition]:
    if experiment.archived:
        raise Conflict("this experiment is archived; unarchive it to add participants")
    conditions = parse_conditions(experiment.conditions)
    if not conditions:
        raise Invalid("this experiment has no conditions")
    return conditions


def _add_with_next_order(
    session: Session, *, experiment: Experiment, conditions: list[AnyCondition],
    counts: Counter[tuple[int, ...]], rng: random.Random,
) -> Participant:
    """A participant with one of the least-used condition orders in `counts` (at random among
    them; counted in), and a waiting run and an assignment per condition. Flushes."""
    orders = list(itertools.permutations(range(len(conditions))))
    fewest = min(counts[o] for o in orders)
    order = rng.choice([o for o in orders if counts[o] == fewest])
    counts[order] += 1
    participant = create_participant(session, experiment=experiment)
    for position, condition_index in enumerate(order):
        run = create_run(
            session, experiment=experiment, condition=conditions[condition_index], seed=rng.randrange(2**31)
        )
        run.status = RunStatus.waiting.value
        assign(session, participant=participant, run=run, position=position)
    return participant
