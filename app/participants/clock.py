"""A timed condition's clock: it runs only while a clip is on offer.

A participant enters a timed condition when the flow says so, but its clock (Assignment's
ends_at) stands still from the moment no clip is on offer to them (none served to them, none
pending in their run): at entry, before the first clip (not admitted yet), or when the queue
runs dry mid-condition (a worker died, a busy host). Each pause is counted (`pauses`,
`paused_s`) and moves the end on by its length; app.vocabulary.active_time leaves pauses out of
the active minutes and labels per minute. Clips come only from a worker training the run, so
"a clip on offer" is "a worker trains their run and clips are ready", with any clips left by a
worker that stopped used up first.

A run a researcher paused (`run_paused`) is one more want of clips: once the clips left are used,
the clock stands still until it is resumed, and nothing given is lost. A condition ends before its
time only when no clip can come (its run done, failed or stopped by a researcher, none left for
them: `end_dry`), its participant is turned away over capacity, or a researcher archives the
experiment anyway while it goes on (`end_now`; archiving is refused while any goes on: `going_on`,
app.runs.service); each records why (`cut_short`, an app.vocabulary.EarlyEnd on
Assignment.ended_early), for the dashboard and sessions.csv.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import Assignment, Participant, Query, QueryStatus, Run, RunRequest, RunStatus
from app.vocabulary import EarlyEnd, current_end


def has_clip(session: Session, *, participant_id: int, run_id: int) -> bool:
    """A clip is on offer to them: one served to them and not answered, or one pending in the run."""
    served = select(Query.id).where(
        Query.run_id == run_id, Query.participant_id == participant_id, Query.status == QueryStatus.served.value
    )
    pending = select(Query.id).where(Query.run_id == run_id, Query.status == QueryStatus.pending.value)
    return bool(session.scalar(select(served.exists())) or session.scalar(select(pending.exists())))


def pause(assignment: Assignment, now: datetime) -> None:
    """No clip on offer: the clock stands still from now (a pause going on stays as it is)."""
    if assignment.paused_since is None:
        assignment.paused_since = now
        assignment.pauses = (assignment.pauses or 0) + 1


def end_pause(assignment: Assignment, now: datetime) -> None:
    """Count the pause going on (if any) without moving the end: the condition is over."""
    if assignment.paused_since is not None:
        assignment.paused_s = (assignment.paused_s or 0.0) + max(0.0, (now - assignment.paused_since).total_seconds())
        assignment.paused_since = None


def resume(assignment: Assignment, now: datetime) -> None:
    """A clip is on offer again: the clock runs, its end moved on by the pause."""
    if assignment.paused_since is None:
        return
    assignment.ends_at = current_end(assignment.ends_at, assignment.paused_since, now)
    end_pause(assignment, now)


def set_offer(assignment: Assignment, *, offered: bool, now: datetime) -> None:
    """Run or stop a started, unfinished condition's clock by whether a clip is on offer."""
    if assignment.started_at is None or assignment.finished_at is not None:
        return
    if offered:
        resume(assignment, now)
    else:
        pause(assignment, now)


# A run in one of these statuses makes no more clips; what a condition cut short by it records.
_RUN_ENDED: dict[str, EarlyEnd] = {
    RunStatus.done.value: EarlyEnd.run_done,
    RunStatus.failed.value: EarlyEnd.run_failed,
    RunStatus.stopped.value: EarlyEnd.run_stopped,
}


def run_end_cause(run: Run) -> EarlyEnd | None:
    """Why no worker will make another clip of this run (done, failed, or stopped by a researcher),
    or None while one may. (While a participant still needs its clips, in its practice, its
    condition or before them, a worker keeps serving a run whose steps are spent:
    trainer.worker.serve_past_budget; this is for what is left: a failed run, a stopped one.)"""
    return _RUN_ENDED.get(run.status)


def run_ended(run: Run) -> bool:
    return run_end_cause(run) is not None


def run_paused(run: Run) -> bool:
    """A researcher paused the run, or asked its worker to (app.runs.service): no clip comes until
    they resume it. Its participants' conditions stand still meanwhile, as for any want of clips,
    and are not ended (a stopped run ends them: run_end_cause); their page says the study is
    paused, with no place in line and no estimate (app.participants.admission.wait_info)."""
    return run.status == RunStatus.paused.value or (
        run.status == RunStatus.running.value and run.requested == RunRequest.pause.value
    )


def cut_short(assignment: Assignment, cause: EarlyEnd, now: datetime) -> None:
    """Record why a started timed condition ends now, before its time (its end as of now, a pause
    going on included, is still to come). Untimed and finished conditions, and ones whose time
    is up, are left as they are; the first cause stays."""
    end = current_end(assignment.ends_at, assignment.paused_since, now)
    if assignment.started_at is None or assignment.finished_at is not None or end is None or now >= end:
        return
    if assignment.ended_early is None:
        assignment.ended_early = cause.value


def end_now(assignment: Assignment, now: datetime, cause: EarlyEnd) -> None:
    """A started timed condition ends now, before its time, flagged with why (untimed and finished
    ones are left as they are). A pause going on is counted, so its active time stops where that
    began: labels per minute are over the time clips were on offer. The participant moves on at
    their next request (time is up)."""
    if assignment.started_at is None or assignment.finished_at is not None or assignment.ends_at is None:
        return
    cut_short(assignment, cause, now)
    end_pause(assignment, now)
    assignment.ends_at = now


def end_dry(assignment: Assignment, now: datetime, cause: EarlyEnd) -> None:
    """Nothing on offer and the run has ended (`cause`, from run_end_cause): the timed condition ends
    now instead of standing still for good (`end_now`)."""
    end_now(assignment, now, cause)


def going_on(session: Session, *, experiment_id: int, now: datetime) -> list[Assignment]:
    """The experiment's timed conditions someone is in now with time left: started, not finished,
    its end (a pause going on moves it on) still to come, its participant still in the study. A
    clock that stands still for want of clips counts: it waits for them."""
    rows = session.scalars(
        select(Assignment)
        .join(Participant, Participant.id == Assignment.participant_id)
        .where(
            Participant.experiment_id == experiment_id, Participant.declined_at.is_(None),
            Participant.turned_away_at.is_(None), Assignment.started_at.is_not(None),
            Assignment.finished_at.is_(None), Assignment.ends_at.is_not(None),
        )
        .order_by(Assignment.id)
    )  # fmt: skip
    return [a for a in rows if (end := current_end(a.ends_at, a.paused_since, now)) is not None and now < end]


def update_clock(session: Session, *, participant: Participant, assignment: Assignment, now: datetime) -> None:
    set_offer(
        assignment, offered=has_clip(session, participant_id=participant.id, run_id=assignment.run_id), now=now
    )
