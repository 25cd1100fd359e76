"""Pause, resume and stop runs; archiving's effect on them; runs whose worker is gone.

- A queued or waiting run is paused or stopped at once. A running run gets a request
  (`Run.requested`): its worker sees it at the next rollout end, saves a checkpoint and lets
  the run go (trainer.worker, trainer.store.release_run), which then reads "paused" or
  "stopped". Nothing learnt is lost; a resumed run goes on from that checkpoint.
- A stopped run is final, like a done one.
- Archiving pauses every unfinished run of the experiment (`paused_by` "archive"): archiving
  can be undone and keeps the data, so its runs can go on too; unarchiving resumes those.
- Archiving is refused while participants are in a timed condition (`archive_conditions`): their
  page would close mid-condition, with no code, while their paid time ran out. Archiving anyway
  is asked for in so many words, and ends those conditions now, flagged `archived`.
- Workers claim only runs somebody still wants (`wanted`): not of an archived experiment, and
  not only of participants who declined or were turned away.
- A run held by a dead worker (heartbeat stopped, app.participants.capacity.is_alive) or one
  whose lease ran out is an orphan: `release_orphans` queues it again (or pauses or stops it,
  as requested), so it reads "running" only while a worker trains it.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import ColumnElement, and_, case, exists, false, or_, select, update
from sqlalchemy.orm import Session

from app.errors import Conflict, NotFound
from app.models import Assignment, Experiment, Participant, Run, RunRequest, RunStatus, WorkerHeartbeat, utcnow
from app.participants import clock
from app.participants.capacity import is_alive
from app.vocabulary import EarlyEnd, condition_name

BY_RESEARCHER = "researcher"
BY_ARCHIVE = "archive"
ENDED = (RunStatus.done.value, RunStatus.failed.value, RunStatus.stopped.value)


def get_run(session: Session, run_id: int) -> Run:
    run = session.get(Run, run_id)
    if run is None:
        raise NotFound(f"no run {run_id}")
    return run


def state(run: Run) -> str:
    """The status as people read it: a running run with a request says what it waits for."""
    if run.status == RunStatus.running.value and run.requested == RunRequest.pause.value:
        return "running, pausing at the next rollout end"
    if run.status == RunStatus.running.value and run.requested == RunRequest.stop.value:
        return "running, stopping at the next rollout end"
    return run.status


def actions(run: Run) -> tuple[str, ...]:
    """What a researcher can do to the run now: some of "pause", "resume", "stop"."""
    if run.status in ENDED or run.requested == RunRequest.stop.value:
        return ()
    if run.status == RunStatus.paused.value or run.requested == RunRequest.pause.value:
        return ("resume", "stop")
    return ("pause", "stop")


def _pause(run: Run, *, by: str) -> None:
    if run.status in (RunStatus.queued.value, RunStatus.waiting.value):
        run.status = RunStatus.paused.value
    elif run.status == RunStatus.running.value:
        run.requested = RunRequest.pause.value
    else:
        return
    run.paused_by = by


def _resumed_status(session: Session, run: Run) -> str:
    """Waiting while its participants have not started (as the run was made), else queued."""
    started = select(Assignment.id).join(Participant, Participant.id == Assignment.participant_id).where(
        Assignment.run_id == run.id, Participant.stage_started_at.is_not(None)
    )
    assigned = select(Assignment.id).where(Assignment.run_id == run.id)
    if run.started_at is None and session.scalar(select(assigned.exists())) and not session.scalar(
        select(started.exists())
    ):
        return RunStatus.waiting.value
    return RunStatus.queued.value


def _resume(session: Session, run: Run) -> None:
    if run.status == RunStatus.paused.value:
        run.status = _resumed_status(session, run)
    if run.requested == RunRequest.pause.value:
        run.requested = None
    run.paused_by = None


def pause(session: Session, *, run: Run) -> Run:
    """Pause a run (commits); a running one at its worker's next rollout end. A retry changes nothing."""
    if run.status in ENDED:
        raise Conflict(f"run {run.id} is {run.status}: it can no longer be paused")
    if run.requested == RunRequest.stop.value:
        raise Conflict(f"run {run.id} is stopping: it can no longer be paused")
    if run.status != RunStatus.paused.value and run.requested is None:
        _pause(run, by=BY_RESEARCHER)
    elif run.paused_by == BY_ARCHIVE:
        run.paused_by = BY_RESEARCHER  # unarchiving leaves it paused now
    session.commit()
    return run


def resume(session: Session, *, run: Run) -> Run:
    """Resume a paused (or pausing) run: workers may claim it again, and it goes on from its
    newest checkpoint (commits)."""
    if run.status != RunStatus.paused.value and run.requested != RunRequest.pause.value:
        raise Conflict(f"run {run.id} is {state(run)}: only a paused run can be resumed")
    if run.experiment.archived:
        raise Conflict(f"run {run.id} belongs to an archived experiment: restore the experiment first")
    _resume(session, run)
    session.commit()
    return run


def stop(session: Session, *, run: Run, now: datetime | None = None) -> Run:
    """Stop a run for good (commits); a running one at its worker's next rollout end, after a
    last checkpoint. A retry changes nothing."""
    if run.status in (RunStatus.done.value, RunStatus.failed.value):
        raise Conflict(f"run {run.id} is {run.status}: it can no longer be stopped")
    if run.status == RunStatus.running.value:
        run.requested = RunRequest.stop.value
    elif run.status != RunStatus.stopped.value:
        run.status = RunStatus.stopped.value
        run.finished_at = now or utcnow()
    session.commit()
    return run


def archive_refusal(n: int) -> str:
    """Why archiving is refused while `n` participants are in a timed condition, and what to do."""
    who = f"{n} participant{'s are' if n != 1 else ' is'} in a timed condition now"
    return (f"{who}: archiving would close their page (\u201cThis study is closed\u201d, with no code) while their "
            "paid time runs out. Wait until they have finished (close the enrolment link so that nobody new "
            "starts), or archive anyway: their conditions then end now, flagged \u201carchived\u201d in sessions.csv "
            "(condition_N_ended_early); pay them for their time.")  # fmt: skip


def archive_conditions(
    session: Session, *, experiment: Experiment, end_conditions: bool, now: datetime | None = None
) -> None:
    """Before archiving: Conflict (archive_refusal) while participants are in a timed condition
    (app.participants.clock.going_on), changing nothing; with `end_conditions` (the researcher
    archives anyway), those conditions end now, flagged EarlyEnd.archived (no commit)."""
    now = now or utcnow()
    conditions = clock.going_on(session, experiment_id=experiment.id, now=now)
    if conditions and not end_conditions:
        raise Conflict(archive_refusal(len({a.participant_id for a in conditions})))
    for assignment in conditions:
        clock.end_now(assignment, now, EarlyEnd.archived)


def pause_for_archive(session: Session, *, experiment: Experiment) -> None:
    """Archiving: pause every run not ended and not paused already (no commit)."""
    for run in session.scalars(select(Run).where(Run.experiment_id == experiment.id)):
        if run.status not in ENDED and run.status != RunStatus.paused.value and run.requested is None:
            _pause(run, by=BY_ARCHIVE)


def resume_after_archive(session: Session, *, experiment: Experiment) -> None:
    """Unarchiving: resume the runs archiving paused; those a researcher paused stay so (no commit)."""
    for run in session.scalars(select(Run).where(Run.experiment_id == experiment.id, Run.paused_by == BY_ARCHIVE)):
        _resume(session, run)


# --- what workers may claim -------------------------------------------------------------------


def wanted() -> ColumnElement[bool]:
    """SQL, correlated to Run: somebody may still want the run trained. Not if its experiment is
    archived, nor if all who were to label it declined consent or were turned away (runs of no
    participant, e.g. scripted raters', are wanted)."""
    archived = select(Experiment.id).where(Experiment.id == Run.experiment_id, Experiment.archived.is_(True))
    assigned = select(Assignment.id).where(Assignment.run_id == Run.id)
    staying = (
        select(Assignment.id)
        .join(Participant, Participant.id == Assignment.participant_id)
        .where(Assignment.run_id == Run.id, Participant.declined_at.is_(None), Participant.turned_away_at.is_(None))
    )
    return and_(~exists(archived), or_(~exists(assigned), exists(staying)))


def let_go_reason(session: Session, *, run_id: int) -> str | None:
    """Why the worker holding this run should let it go at this rollout end, or None."""
    row = session.execute(select(Run.requested, wanted()).where(Run.id == run_id)).one_or_none()
    if row is None:
        return None
    requested, still_wanted = row
    if requested is not None:
        return f"a researcher asked to {requested} it"
    if not still_wanted:
        return "nobody wants it trained (its experiment is archived, or its participants left)"
    return None


def dead_workers(session: Session, *, now: datetime) -> list[str]:
    """Workers whose heartbeat stopped (or that stopped cleanly)."""
    return [row.worker_id for row in session.scalars(select(WorkerHeartbeat)) if not is_alive(row, now)]


def orphaned(now: datetime, dead: list[str]) -> ColumnElement[bool]:
    """SQL: a running run whose worker is dead or whose lease ran out."""
    return and_(
        Run.status == RunStatus.running.value,
        or_(Run.lease_expires_at < now, Run.worker_id.in_(dead) if dead else false()),
    )


def let_go_values(now: datetime) -> dict[str, Any]:
    """The columns of a run its worker lets go (or lost): queued again, or paused or stopped as a
    researcher asked, the request cleared. One rule for the worker's release and the orphans'."""
    requested_stop = Run.requested == RunRequest.stop.value
    return dict(
        status=case(
            (Run.requested == RunRequest.pause.value, RunStatus.paused.value),
            (requested_stop, RunStatus.stopped.value),
            else_=RunStatus.queued.value,
        ),
        finished_at=case((requested_stop, now), else_=Run.finished_at),
        requested=None, worker_id=None, lease_expires_at=None,
    )


def release_orphans(
    session: Session, *, now: datetime | None = None, dead: list[str] | None = None
) -> list[int]:
    """Queue the orphans again, or pause or stop those with a request; returns their ids.
    `dead`: the dead workers, if the caller has read them already. Writes (and commits) only
    when there are any, so a page that calls it adds no lock."""
    now = now or utcnow()
    dead = dead_workers(session, now=now) if dead is None else dead
    ids = list(session.scalars(select(Run.id).where(orphaned(now, dead))))
    if not ids:
        return []
    session.execute(
        update(Run).where(Run.id.in_(ids), orphaned(now, dead)).values(**let_go_values(now))
        .execution_options(synchronize_session=False)
    )
    session.commit()
    return ids


# --- who holds what ---------------------------------------------------------------------------


@dataclass(frozen=True)
class HeldRun:
    """A run a live worker trains now, with its experiment."""

    worker_id: str
    run_id: int
    status: str  # as `state` reads it
    experiment_id: int
    experiment_name: str
    archived: bool

    def describe(self) -> str:
        archived = ", archived" if self.archived else ""
        return (f"{self.worker_id}: run {self.run_id} of experiment {self.experiment_id} "
                f"({self.experiment_name}{archived}), {self.status}")  # fmt: skip


def held_runs(session: Session, *, now: datetime | None = None) -> list[HeldRun]:
    """Every run a live worker holds, of any experiment (archived ones included), by worker."""
    now = now or utcnow()
    out = []
    rows = session.execute(
        select(WorkerHeartbeat, Run, Experiment)
        .join(Run, Run.id == WorkerHeartbeat.run_id)
        .join(Experiment, Experiment.id == Run.experiment_id)
        .order_by(WorkerHeartbeat.worker_id)
    ).all()
    for beat, run, experiment in rows:
        if is_alive(beat, now):
            out.append(HeldRun(beat.worker_id, run.id, state(run), experiment.id, experiment.name, experiment.archived))
    return out


@dataclass(frozen=True)
class RunRow:
    """One run on the experiment page: its state, progress, worker and the buttons it gets."""

    run: Run
    condition: str
    status: str  # as `state` reads it
    worker_id: str | None  # the live worker training it, if any
    actions: tuple[str, ...]


def run_rows(session: Session, *, experiment: Experiment, now: datetime | None = None) -> list[RunRow]:
    now = now or utcnow()
    release_orphans(session, now=now)
    holders = {h.run_id: h.worker_id for h in held_runs(session, now=now)}
    return [
        RunRow(run, condition_name(run.feedback_kind, run.n_classes), state(run), holders.get(run.id), actions(run))
        for run in session.scalars(select(Run).where(Run.experiment_id == experiment.id).order_by(Run.id))
    ]
