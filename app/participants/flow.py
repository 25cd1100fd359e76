"""A participant's way through a study, as a list of stages derived from the experiment.

"study" flow (paper §6): consent → sample videos → for each condition in the participant's
order: [practice] → condition (timed) → [questionnaire] → [break between conditions] →
[final comparison questionnaire] → thanks. "open" flow: one untimed condition, for the demo
and scripted raters.

The server keeps the stage index and when it started, so a reload or a server restart
returns the participant to where they were, and every timer runs from stored start times.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Literal

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from app.enrolment.codes import record_ending
from app.errors import Conflict, ErrorCode, NotFound
from app.models import Assignment, Experiment, Label, Participant, Run, RunStatus, utcnow
from app.participants import clock
from app.vocabulary import current_end, practice_answers

StageKind = Literal["consent", "samples", "practice", "condition", "questionnaire", "break", "thanks"]


@dataclass(frozen=True)
class Stage:
    index: int
    kind: StageKind
    position: int | None = None  # which condition (assignment position) it belongs to
    questionnaire: str | None = None


@dataclass(frozen=True)
class StageState:
    """The stage a participant is in now, with its timing."""

    stage: Stage
    started_at: datetime | None
    ends_at: datetime | None  # for timed stages (condition, break)
    assignment: Assignment | None  # for practice, condition and its questionnaire
    practice_left: int | None  # practice labels still to give
    total: int  # stages in all

    @property
    def is_last(self) -> bool:
        return self.stage.kind == "thanks" or (self.stage.kind == "condition" and self.ends_at is None)


def stages_for(experiment: Experiment, n_conditions: int) -> list[Stage]:
    """The stages every participant of this experiment goes through, in order."""
    kinds: list[tuple[StageKind, int | None, str | None]] = []
    if experiment.flow == "open":
        kinds.append(("condition", 0, None))
    else:
        kinds += [("consent", None, None), ("samples", None, None)]
        for position in range(n_conditions):
            if experiment.practice_queries > 0:
                kinds.append(("practice", position, None))
            kinds.append(("condition", position, None))
            if experiment.questionnaire_after_condition:
                kinds.append(("questionnaire", position, experiment.questionnaire_after_condition))
            if position < n_conditions - 1 and experiment.break_minutes > 0:
                kinds.append(("break", None, None))
        if experiment.questionnaire_final:
            kinds.append(("questionnaire", None, experiment.questionnaire_final))
        kinds.append(("thanks", None, None))
    return [Stage(i, kind, pos, q) for i, (kind, pos, q) in enumerate(kinds)]


def _experiment(session: Session, participant: Participant) -> Experiment:
    # No query when the participant was loaded with it (app.participants.labelling.get_participant).
    return participant.experiment


def _assignments(session: Session, participant: Participant) -> list[Assignment]:
    # Loaded with the participant, with their runs (app.participants.labelling.get_participant);
    # else a lookup, in position order (the relationship's order_by).
    return list(participant.assignments)


LeftAs = Literal["declined", "full"]


def left_as(*, declined_at: datetime | None, turned_away_at: datetime | None) -> LeftAs | None:
    """Why a participant left the study before its end: they declined consent, or were turned away
    because it was full (app.enrolment.service); None while they take part or finished it."""
    if turned_away_at is not None:
        return "full"
    if declined_at is not None:
        return "declined"
    return None


def has_left(participant: Participant) -> bool:
    """Declined consent or turned away (app.enrolment.service): their page is the last one, whatever the stage."""
    return left_as(declined_at=participant.declined_at, turned_away_at=participant.turned_away_at) is not None


def check_in_study(participant: Participant) -> None:
    """Conflict `left_study` for a participant who has left: the page reloads to show its end."""
    if has_left(participant):
        raise Conflict("you have left the study: reload the page for your code", code=ErrorCode.left_study)


def stages_of(session: Session, participant: Participant) -> list[Stage]:
    return stages_for(_experiment(session, participant), len(_assignments(session, participant)))


def practice_labels_given(session: Session, *, participant: Participant, run_id: int) -> int:
    """Practice answers that use up the round, skips included (app.vocabulary.practice_answers)."""
    return session.scalar(
        select(func.count(Label.id)).where(
            Label.participant_id == participant.id, Label.run_id == run_id, *practice_answers()
        )
    ) or 0


def current_state(session: Session, *, participant: Participant, now: datetime | None = None) -> StageState:
    """The participant's stage now; a condition's end as of `now` (default: the clock's now), which
    a pause going on moves on (app.vocabulary.current_end)."""
    experiment = _experiment(session, participant)
    assignments = _assignments(session, participant)
    stages = stages_for(experiment, len(assignments))
    if not stages or participant.stage_index >= len(stages):
        raise NotFound("this participant has no stages")
    stage = stages[participant.stage_index]
    assignment = assignments[stage.position] if stage.position is not None else None
    ends_at = None
    practice_left = None
    if stage.kind == "condition" and assignment is not None:
        ends_at = current_end(assignment.ends_at, assignment.paused_since, now or utcnow())
    elif stage.kind == "break" and participant.stage_started_at is not None:
        ends_at = participant.stage_started_at + timedelta(minutes=experiment.break_minutes)
    elif stage.kind == "practice" and assignment is not None:
        given = practice_labels_given(session, participant=participant, run_id=assignment.run_id)
        practice_left = max(0, experiment.practice_queries - given)
        if practice_left and _run_ended_dry(session, participant, assignment):
            practice_left = 0  # nothing more to practise on
    return StageState(stage, participant.stage_started_at, ends_at, assignment, practice_left, len(stages))


def _run_ended_dry(session: Session, participant: Participant, assignment: Assignment) -> bool:
    """The assignment's run has ended and has no clip left to offer them (clock.run_ended)."""
    if not clock.run_ended(assignment.run):
        return False  # the common case: no query
    return not clock.has_clip(session, participant_id=participant.id, run_id=assignment.run_id)


def _may_leave(state: StageState, now: datetime) -> None:
    """Conflict unless the participant may move on from this stage now."""
    kind = state.stage.kind
    if kind == "thanks":
        raise Conflict("the study is complete", code=ErrorCode.study_complete)
    if kind == "condition":
        if state.ends_at is None:
            raise Conflict("this condition is untimed and has no next stage", code=ErrorCode.untimed_condition)
        if now < state.ends_at:
            raise Conflict("this condition is still running", code=ErrorCode.condition_running)
    if kind == "break" and state.ends_at is not None and now < state.ends_at:
        raise Conflict("the break is not over yet", code=ErrorCode.break_not_over)
    if kind == "questionnaire":
        raise Conflict("submit the questionnaire to continue", code=ErrorCode.questionnaire_required)
    if kind == "consent":
        raise Conflict("give consent to continue", code=ErrorCode.consent_required)


def _begin_stage(session: Session, *, participant: Participant, now: datetime) -> None:
    """Do what being in the current stage from `now` means: start its timers. Leaves no stage."""
    experiment = _experiment(session, participant)
    assignments = _assignments(session, participant)
    stage = stages_for(experiment, len(assignments))[participant.stage_index]
    participant.stage_started_at = now
    if experiment.started_at is None:
        experiment.started_at = now  # from now on the experiment can no longer be edited
    if stage.kind == "condition" and stage.position is not None:
        assignment = assignments[stage.position]
        if assignment.started_at is None:
            assignment.started_at = now
            if experiment.flow == "study":
                assignment.ends_at = now + timedelta(minutes=experiment.condition_minutes)
            # No clip on offer yet: the clock stands still until one is (app.participants.clock).
            clock.update_clock(session, participant=participant, assignment=assignment, now=now)


def enter_stage(session: Session, *, participant: Participant, index: int, now: datetime) -> None:
    """Leave the current stage for stage `index` (another one) and start that one's timers."""
    if index == participant.stage_index:
        raise ValueError(f"the participant is already at stage {index}")
    experiment = _experiment(session, participant)
    assignments = _assignments(session, participant)
    previous = stages_for(experiment, len(assignments))[participant.stage_index]
    if previous.kind == "condition" and previous.position is not None:
        clock.end_pause(assignments[previous.position], now)
        assignments[previous.position].finished_at = now  # the participant moved on
    participant.stage_index = index
    _begin_stage(session, participant=participant, now=now)
    if stages_for(experiment, len(assignments))[index].kind == "thanks":
        record_ending(session, participant=participant)  # the code their last page shows, kept as shown
    session.commit()


def advance(session: Session, *, participant: Participant, from_index: int, now: datetime) -> StageState:
    """Leave stage `from_index` for the next one.

    Idempotent: if the participant already left `from_index` (a retried request), this
    returns the current state and changes nothing; any other stale index is a Conflict.
    """
    if participant.stage_index == from_index + 1:
        return current_state(session, participant=participant)
    if participant.stage_index != from_index:
        raise Conflict(
            f"the participant is at stage {participant.stage_index}, not {from_index}", code=ErrorCode.stage_mismatch
        )
    state = current_state(session, participant=participant, now=now)
    _may_leave(state, now)
    if from_index + 1 >= len(stages_of(session, participant)):
        raise Conflict("this is the last stage", code=ErrorCode.last_stage)
    enter_stage(session, participant=participant, index=from_index + 1, now=now)
    return current_state(session, participant=participant)


def start(session: Session, *, participant: Participant, now: datetime) -> None:
    """Record the start of the first stage (on the first visit) and queue the participant's runs,
    so the trainer has clips ready by the time they reach a condition."""
    if participant.stage_started_at is None:
        if current_state(session, participant=participant).stage.kind == "condition":
            # The open flow's condition begins on the first visit. Nothing is left, so nothing
            # is marked finished (entering the same stage again used to finish it at once).
            _begin_stage(session, participant=participant, now=now)
        else:
            participant.stage_started_at = now
    if has_left(participant):
        return  # declined or turned away (app.enrolment.service): nobody will label their runs
    run_ids = [a.run_id for a in _assignments(session, participant)]
    session.execute(
        update(Run).where(Run.id.in_(run_ids), Run.status == RunStatus.waiting.value).values(status=RunStatus.queued.value)
    )
    session.commit()


@dataclass(frozen=True)
class LabellingTarget:
    """Where a label goes now: the run of the stage's assignment, practice or for real."""

    assignment: Assignment
    run: Run
    practice: bool
    ends_at: datetime | None


def labelling_target(
    session: Session, *, participant: Participant, now: datetime, for_undo: bool = False
) -> LabellingTarget:
    """The run the participant labels for now, or Conflict if no labelling stage is open.

    An undo is allowed after the last practice label, so that label can still be taken back.
    """
    check_in_study(participant)
    state = current_state(session, participant=participant, now=now)
    if state.stage.kind not in ("practice", "condition") or state.assignment is None:
        raise Conflict("no labelling condition is open for this participant", code=ErrorCode.no_labelling_stage)
    run = state.assignment.run
    if state.stage.kind == "practice":
        if state.practice_left == 0 and not for_undo:
            raise Conflict("the practice round is finished", code=ErrorCode.practice_finished)
        return LabellingTarget(state.assignment, run, True, None)
    if state.assignment.started_at is None:
        raise Conflict("this condition has not started", code=ErrorCode.condition_not_started)
    if state.ends_at is not None and now >= state.ends_at:
        raise Conflict("time is up for this condition: no more labels are accepted", code=ErrorCode.time_up)
    return LabellingTarget(state.assignment, run, False, state.ends_at)
