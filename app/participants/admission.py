"""Admission: who waits for clips is told why, and who waits too long is turned away.

While waiting, the page shows their place in line and an estimated wait (`wait_info`). A
self-enrolled participant who waited longer than the link's max_wait_minutes before giving any
label (practice included) is turned away with its "study is full right now" code (app.enrolment.service).
A condition's clock, which stands still while they wait, is app.participants.clock.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.models import Assignment, EnrolmentLink, Label, Participant, Run, RunStatus
from app.participants import capacity, clock
from app.vocabulary import current_end


# --- waiting: place in line, estimated wait, and the maximum wait -----------------------------------


@dataclass(frozen=True)
class WaitInfo:
    """What the waiting page says."""

    since: datetime | None  # waiting since (the pause, or the practice stage's start)
    place: int | None  # 1: theirs is the next run a worker takes; None: a worker trains it now
    workers_alive: int
    estimated_wait_s: float | None  # None: cannot be told (no worker alive, or untimed conditions)
    max_wait_s: float | None  # self-enrolled: turned away after this long; None: no limit
    paused: bool = False  # a researcher paused their run: no place in line, no estimate, until resumed


def _run_free_at(session: Session, run_id: int, needs: dict[int, capacity.RunNeed], now: datetime) -> datetime | None:
    """When a worker training this run will be free: now if nobody labels it now (it yields at its
    next rollout), else when the last of its labellers' conditions ends; None if untimed."""
    need = needs.get(run_id)
    if need is None or need.need != capacity.NEED_NOW:
        return now
    ends = [
        current_end(a.ends_at, a.paused_since, now)
        for a in session.scalars(
            select(Assignment).where(
                Assignment.run_id == run_id, Assignment.finished_at.is_(None), Assignment.started_at.is_not(None)
            )
        )
    ]
    if not ends or any(e is None for e in ends):
        return None
    return max(max(e for e in ends if e is not None), now)


def _held_runs(session: Session, worker_ids: list[str]) -> dict[str, int]:
    """Which run each of these workers holds now, by the runs' own rows (status running, its
    worker): the claim sets both in one statement, where a heartbeat names the run up to a beat
    later and goes on naming it a beat after the worker let it go."""
    if not worker_ids:
        return {}
    rows = session.execute(
        select(Run.worker_id, Run.id).where(Run.status == RunStatus.running.value, Run.worker_id.in_(worker_ids))
    )
    return {worker_id: run_id for worker_id, run_id in rows}


def wait_info(
    session: Session, *, participant: Participant, run_id: int, since: datetime | None, now: datetime
) -> WaitInfo:
    """Place in line and an estimated wait: the one computation behind the waiting page's words
    and the API's Wait-* headers. From what is known: the live workers, the runs they hold and
    when those free them, the runs ahead of theirs in the claim order (app.participants.capacity),
    and the condition length each of those will hold a worker for. No estimate (None) when it
    cannot be told: no worker alive, or a worker busy with an untimed condition; and none while a
    worker holds their own run (clips are coming). A run a researcher paused (app.participants.clock.run_paused)
    has no place in line and no estimate: no worker takes it until it is resumed, whenever that is
    (`paused`); nor does it hold a place ahead of anyone else's."""
    state = capacity.capacity(session, now=now)
    link = session.scalar(select(EnrolmentLink).where(EnrolmentLink.experiment_id == participant.experiment_id))
    max_wait_s = link.max_wait_minutes * 60 if link is not None and participant.external_id is not None else None
    live = [w.worker_id for w in state.workers if w.alive]
    run = session.get(Run, run_id)
    if run is not None and clock.run_paused(run):
        return WaitInfo(since, None, len(live), None, max_wait_s, paused=True)
    held = _held_runs(session, live)
    if run_id in held.values():
        return WaitInfo(since, None, len(live), None, max_wait_s)
    needs = capacity.run_needs(session, now=now)
    waiting_runs = sorted(
        {p.run_id for p in state.waiting if p.run_id not in held.values() and not p.paused} | {run_id},
        key=lambda r: needs[r].key if r in needs else (capacity.NO_NEED, participant.id, r),
    )
    place = waiting_runs.index(run_id) + 1
    if not live:
        return WaitInfo(since, place, 0, None, max_wait_s)
    free: list[datetime] = []
    for worker_id in live:
        at = now if worker_id not in held else _run_free_at(session, held[worker_id], needs, now)
        if at is None:
            return WaitInfo(since, place, len(live), None, max_wait_s)
        free.append(at)
    heapq.heapify(free)
    hold = timedelta(minutes=participant.experiment.condition_minutes)
    for _ in range(place - 1):  # each run ahead holds the next free worker for one condition
        heapq.heappush(free, heapq.heappop(free) + hold)
    start = heapq.heappop(free)
    return WaitInfo(since, place, len(live), max(0.0, (start - now).total_seconds()), max_wait_s)


def should_turn_away(session: Session, *, participant: Participant, since: datetime | None, now: datetime) -> bool:
    """A self-enrolled participant waited longer than the link allows before labelling anything
    (practice and undone labels count too: who has worked is never sent away as "full")."""
    if participant.external_id is None or since is None:
        return False
    link = session.scalar(select(EnrolmentLink).where(EnrolmentLink.experiment_id == participant.experiment_id))
    if link is None or now - since < timedelta(minutes=link.max_wait_minutes):
        return False
    labels = session.scalar(select(func.count(Label.id)).where(Label.participant_id == participant.id))
    return not labels
