"""The participant's side of a study, between labelling: consent, questionnaires, stage info."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, defer

from app import questionnaire as questionnaires
from app.conditions import parse_conditions
from app.errors import Conflict, ErrorCode, Invalid
from app.models import Experiment, Participant, QuestionnaireResponse, Run, SampleVideo
from app.participants import flow
from app.participants.labelling import count_labels
from app.schemas import ConditionOut, StageOut


def stage_out(session: Session, *, participant: Participant, now: datetime) -> StageOut:
    state = flow.current_state(session, participant=participant, now=now)
    condition = None
    labels_given = 0
    if state.assignment is not None:
        run = state.assignment.run  # loaded with it
        condition = ConditionOut(kind=run.feedback_kind, classes=run.class_labels)  # type: ignore[arg-type]
        labels_given = count_labels(
            session, participant=participant, run_id=run.id, practice=state.stage.kind == "practice"
        )
    return StageOut(
        index=state.stage.index,
        total=state.total,
        kind=state.stage.kind,
        position=state.stage.position,
        questionnaire=state.stage.questionnaire,
        started_at=state.started_at,
        ends_at=state.ends_at,
        seconds_left=max(0.0, (state.ends_at - now).total_seconds()) if state.ends_at is not None else None,
        practice_left=state.practice_left,
        condition=condition,
        labels_given=labels_given,
        left=flow.has_left(participant),
    )


_WAYS = ("one", "two", "three", "four", "five")


def duration_words(minutes: float) -> str:
    """A length as a participant reads it: "1 minute", "2 minutes", "1.5 minutes", "30 seconds"."""
    if minutes < 1:
        seconds = round(minutes * 60)
        return f"{seconds} second{'' if seconds == 1 else 's'}"
    return f"{minutes:g} minute{'' if minutes == 1 else 's'}"


def consent_summary(experiment: Experiment) -> str:
    """The consent page's account of the study, written from its settings (the researcher's own
    consent text follows it): how many ways, how long each, questionnaires, the break."""
    n = len(experiment.conditions)
    text = "You will teach a simulated robot by labelling short clips of its behaviour"
    if n > 1:
        text += f", in {_WAYS[n - 1] if n <= len(_WAYS) else n} ways"
    text += f", for {duration_words(experiment.condition_minutes)}{' each' if n > 1 else ''}"
    if experiment.questionnaire_after_condition:
        text += f", with a short questionnaire after {'each' if n > 1 else 'it'}"
    if n > 1 and experiment.break_minutes > 0:
        text += " and a break in between"
    return text + ". Your answers are stored under a random code, not your name."


def condition_names(session: Session, *, participant: Participant) -> list[str]:
    """The participant's conditions, in their order, as questionnaires name them."""
    experiment = session.get(Experiment, participant.experiment_id)
    assert experiment is not None
    names = []
    for assignment in participant.assignments:
        run = session.get(Run, assignment.run_id)
        assert run is not None
        names.append(run.feedback_kind)
    # Two rating conditions with different n need telling apart.
    if len(set(names)) < len(names):
        names = [c.name for c in parse_conditions(experiment.conditions)]
    return names


def give_consent(session: Session, *, participant: Participant, from_stage: int, consent: bool, now: datetime) -> None:
    if not consent:
        raise Invalid("consent is required to take part", code=ErrorCode.consent_required)
    if participant.stage_index == from_stage + 1:
        return  # a retried request
    state = flow.current_state(session, participant=participant)
    if state.stage.index != from_stage or state.stage.kind != "consent":
        raise Conflict("the participant is not at the consent stage", code=ErrorCode.stage_mismatch)
    flow.enter_stage(session, participant=participant, index=from_stage + 1, now=now)


def submit_questionnaire(
    session: Session, *, participant: Participant, from_stage: int, answers: dict, now: datetime
) -> None:
    """Store the answers to the current stage's questionnaire and move on. A retry is a no-op."""
    if participant.stage_index == from_stage + 1 and session.scalar(
        select(QuestionnaireResponse.id).where(
            QuestionnaireResponse.participant_id == participant.id, QuestionnaireResponse.stage_index == from_stage
        )
    ):
        return
    state = flow.current_state(session, participant=participant)
    if state.stage.index != from_stage or state.stage.kind != "questionnaire" or state.stage.questionnaire is None:
        raise Conflict("the participant is not at a questionnaire stage", code=ErrorCode.stage_mismatch)
    definition = questionnaires.load(state.stage.questionnaire)
    clean = questionnaires.validate_answers(
        definition, answers, condition_names=condition_names(session, participant=participant)
    )
    session.add(
        QuestionnaireResponse(
            participant_id=participant.id,
            questionnaire=definition.id,
            stage_index=from_stage,
            assignment_id=state.assignment.id if state.assignment is not None else None,
            answers=clean,
            submitted_at=now,
        )
    )
    try:
        session.flush()
    except IntegrityError:
        session.rollback()
        return  # the same submission raced in twice; the first one is stored
    flow.enter_stage(session, participant=participant, index=from_stage + 1, now=now)


def sample_videos(session: Session, *, experiment_id: int) -> list[SampleVideo]:
    return list(
        session.scalars(
            select(SampleVideo)
            .options(defer(SampleVideo.video))  # the page lists them; each video is streamed by its own URL
            .where(SampleVideo.experiment_id == experiment_id)
            .order_by(SampleVideo.desired.desc(), SampleVideo.id)
        )
    )
