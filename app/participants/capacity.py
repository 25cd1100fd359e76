"""Capacity: which runs people need trained now, which workers are alive, who waits for clips.

A worker trains one run at a time and each participant's condition has its own run, so with
fewer workers than people labelling somebody waits. One rule, used by the trainer's claim
order (trainer.store.claim_run, should_yield), whether a run past its steps keeps serving clips
(`clips_needed`), the dashboard and `python -m app status`:

- need 0, "now": a participant is in the run's practice or condition stage;
- need 1, "next": the run's condition is the participant's next one (consent, samples, a
  questionnaire or the break before it);
- need 2, "later": a later condition of a participant who has started;
- no need: nobody who has started will label the run.

Within a need, the participant who arrived first (lowest id) comes first.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session, selectinload

from app.errors import NotFound
from app.models import Assignment, Experiment, Participant, Run, RunStatus, WorkerHeartbeat
from app.participants.clock import has_clip, run_paused
from app.participants.flow import current_state
from app.vocabulary import condition_name

NEED_NOW = 0
NEED_NEXT = 1
NEED_LATER = 2
NO_NEED = 3  # nobody who has started will label the run

# A worker that missed this many heartbeats in a row is taken for dead: 30 s at the default 5 s.
# Three (15 s) let a second worker take the run of a live one whose beats a loaded host delayed
# (SQLite's lock held past its busy timeout, a compile holding the GIL): seen in the suite.
MISSED_BEATS = 6


@dataclass(frozen=True)
class RunNeed:
    """How soon people need a run's clips, and who: the best need over its participants."""

    run_id: int
    need: int  # NEED_NOW, NEED_NEXT or NEED_LATER
    first_participant_id: int  # the earliest arrival with this need

    @property
    def key(self) -> tuple[int, int, int]:
        """The claim order: need, then arrival, then the run."""
        return (self.need, self.first_participant_id, self.run_id)


@dataclass(frozen=True)
class Labeller:
    """A participant in a labelling stage (practice or condition) now."""

    participant_id: int
    participant_code: str
    experiment_id: int
    run_id: int
    condition: str
    practice: bool
    waiting: bool  # nothing to label: no clip served to them and none pending in the run
    paused: bool = False  # their run is paused by a researcher (app.participants.clock.run_paused)


def _started_participants(session: Session, experiment_id: int | None) -> list[Participant]:
    """Who has started, has not declined and still has a condition to do."""
    unfinished = (
        select(Assignment.id)
        .where(Assignment.participant_id == Participant.id, Assignment.finished_at.is_(None))
        .exists()
    )
    where = [Participant.stage_started_at.is_not(None), Participant.declined_at.is_(None), unfinished]
    if experiment_id is not None:
        where.append(Participant.experiment_id == experiment_id)
    return list(
        session.scalars(
            select(Participant)
            .where(*where)
            .options(
                selectinload(Participant.experiment),
                selectinload(Participant.assignments).selectinload(Assignment.run),
            )
            .order_by(Participant.id)
        )
    )


def _current(session: Session, participant: Participant, now: datetime):  # type: ignore[no-untyped-def]
    try:
        return current_state(session, participant=participant, now=now)  # a paused clock's end as of `now`
    except NotFound:  # a participant past their stages: no need for anyone
        return None


def _needs_and_labellers(
    session: Session, *, experiment_id: int | None, now: datetime
) -> tuple[dict[int, RunNeed], list[tuple[Participant, Assignment, bool]]]:
    needs: dict[int, RunNeed] = {}
    labelling: list[tuple[Participant, Assignment, bool]] = []

    def note(run_id: int, need: int, participant_id: int) -> None:
        candidate = RunNeed(run_id, need, participant_id)
        if run_id not in needs or candidate.key < needs[run_id].key:
            needs[run_id] = candidate

    for participant in _started_participants(session, experiment_id):
        state = _current(session, participant, now)
        if state is None or state.stage.kind == "thanks":
            continue
        current = None
        if state.stage.kind in ("practice", "condition") and state.assignment is not None:
            time_up = state.stage.kind == "condition" and state.ends_at is not None and now >= state.ends_at
            if not time_up:
                current = state.assignment
                note(current.run_id, NEED_NOW, participant.id)
                # A finished practice round waits for its condition, which needs the same run.
                if state.practice_left != 0:
                    labelling.append((participant, current, state.stage.kind == "practice"))
        rest = [a for a in participant.assignments if a.finished_at is None and a is not current]
        if state.stage.kind == "condition" and current is None and state.assignment is not None:
            rest = [a for a in rest if a is not state.assignment]  # its time is up: it needs nothing more
        for i, assignment in enumerate(rest):
            note(assignment.run_id, NEED_NEXT if i == 0 and current is None else NEED_LATER, participant.id)
    return needs, labelling


def run_needs(session: Session, *, now: datetime, experiment_id: int | None = None) -> dict[int, RunNeed]:
    """Every run somebody who has started still needs, by run id (see the module's rule)."""
    return _needs_and_labellers(session, experiment_id=experiment_id, now=now)[0]


def clips_needed(session: Session, *, run_id: int, now: datetime) -> RunNeed | None:
    """How soon someone in the study still needs this run's clips, or None: nobody will label it
    again. The one rule for keeping a run whose steps are spent (trainer.worker.serve_past_budget).

    Needed: a participant who has started the study and not left it (declined, turned away)
    will still label this run in a timed condition: they are in its practice round, in its
    condition with time left, or in a stage before them (consent, samples, an earlier condition,
    a questionnaire, a break). The need is `run_needs`' (now, next, later). Why all of these: a
    timed condition must last its time, and its clock stands still while no clip is on offer;
    a run done before its participant reaches the condition (practice drained it, or it trained
    while they were elsewhere) would leave them only the clips queued already, and their
    condition would end early at the next request (app.participants.clock.end_dry).

    Not needed: a condition whose time is up or that they moved on from, anyone who left, and an
    untimed ("open" flow) condition: it has no end to serve up to, so its run ends at its steps
    as it always has (the demo, scripted raters)."""
    experiment = session.scalar(select(Experiment).join(Run, Run.experiment_id == Experiment.id).where(Run.id == run_id))
    if experiment is None or experiment.flow != "study":
        return None
    return run_needs(session, now=now, experiment_id=experiment.id).get(run_id)


def labellers(session: Session, *, now: datetime, experiment_id: int | None = None) -> list[Labeller]:
    """Everyone in a labelling stage now (practice to give, or condition time left), and whether
    they wait for clips."""
    _, labelling = _needs_and_labellers(session, experiment_id=experiment_id, now=now)
    out = []
    for participant, assignment, practice in labelling:
        run = assignment.run
        out.append(
            Labeller(
                participant_id=participant.id,
                participant_code=participant.code,
                experiment_id=participant.experiment_id,
                run_id=run.id,
                condition=condition_name(run.feedback_kind, run.n_classes),
                practice=practice,
                waiting=not has_clip(session, participant_id=participant.id, run_id=run.id),
                paused=run_paused(run),
            )
        )
    return out


# --- workers -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class WorkerState:
    worker_id: str
    run_id: int | None  # the run it trains now; None while it polls for one
    started_at: datetime
    seen_at: datetime
    alive: bool


def is_alive(row: WorkerHeartbeat, now: datetime) -> bool:
    """A worker is alive while it has not stopped and its heartbeats keep coming."""
    return row.stopped_at is None and now - row.seen_at <= timedelta(seconds=MISSED_BEATS * row.beat_s)


def workers(session: Session, *, now: datetime, recent: timedelta = timedelta(hours=1)) -> list[WorkerState]:
    """The workers seen within `recent`, alive or not, newest first."""
    rows = session.scalars(
        select(WorkerHeartbeat).where(WorkerHeartbeat.seen_at >= now - recent).order_by(WorkerHeartbeat.seen_at.desc())
    )
    return [
        WorkerState(r.worker_id, r.run_id if is_alive(r, now) else None, r.started_at, r.seen_at, is_alive(r, now))
        for r in rows
    ]


@dataclass(frozen=True)
class Capacity:
    """Workers and people, as the dashboard and `status` show them."""

    workers: list[WorkerState]
    training: list[int]  # run ids a live worker trains now (of the experiment, when given one)
    labelling: list[Labeller]

    @property
    def alive(self) -> int:
        return sum(w.alive for w in self.workers)

    @property
    def waiting(self) -> list[Labeller]:
        return [p for p in self.labelling if p.waiting]

    @property
    def warning(self) -> str | None:
        """What a researcher should know now, or None. Who waits for a run a researcher paused is
        said apart: no worker will take it, whatever the workers do, until it is resumed."""
        waiting = self.waiting
        if not waiting:
            return None
        paused = sorted({p.run_id for p in waiting if p.paused})
        said = []
        if paused:
            n = sum(p.paused for p in waiting)
            said.append(
                f"{_who(n)}: run{'s' if len(paused) != 1 else ''} {', '.join(str(r) for r in paused)} "
                f"paused (their time stands still: resume, or stop to end their condition)"
            )
        rest = [p for p in waiting if not p.paused]
        if rest:
            said.append(self._why_waiting(rest))
        return "; ".join(said)

    def _why_waiting(self, waiting: list[Labeller]) -> str:
        who = _who(len(waiting))
        if self.alive == 0:
            return f"{who}: no trainer worker is alive (start one: python -m trainer)"
        untrained = sorted({p.run_id for p in waiting} - set(self.training))
        if untrained:
            runs = ", ".join(str(r) for r in untrained)
            free = sum(w.alive and w.run_id is None for w in self.workers)
            workers = f"{self.alive} worker{'s' if self.alive != 1 else ''} alive"
            busy = f"{free} free: taking one" if free else "all busy"
            return f"{who}: run{'s' if len(untrained) != 1 else ''} {runs} not being trained ({workers}, {busy})"
        return f"{who}: their runs are training but have no clips ready yet"


def _who(n: int) -> str:
    return f"{n} participant{'s' if n != 1 else ''} wait{'s' if n == 1 else ''} for clips"


def capacity(session: Session, *, now: datetime, experiment_id: int | None = None) -> Capacity:
    states = workers(session, now=now)
    training_ids = {w.run_id for w in states if w.alive and w.run_id is not None}
    if experiment_id is not None and training_ids:
        training_ids = set(
            session.scalars(select(Run.id).where(Run.id.in_(training_ids), Run.experiment_id == experiment_id))
        )
    running = {
        r for r in training_ids if session.scalar(select(Run.status).where(Run.id == r)) == RunStatus.running.value
    }
    return Capacity(workers=states, training=sorted(running), labelling=labellers(session, now=now, experiment_id=experiment_id))
