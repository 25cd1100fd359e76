"""The participant's page and their way through a study: consent, sample videos, practice,
conditions, questionnaires, break, thanks. One URL, /p/{token}, shows whichever stage they are in."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import HTMLResponse

from app import pages
from app import questionnaire as questionnaires
from app.deps import SessionDep, WriterSessionDep
from app.enrolment import service as enrolment
from app.errors import Gone, NotFound
from app.markdown import render_markdown
from app.middleware import NO_STORE, no_store
from app.models import class_count, utcnow
from app.participants import flow, study
from app.participants.labelling import get_participant
from app.raters import anchors
from app.schemas import AdvanceIn, ConsentIn, QuestionnaireIn, StageOut

router = APIRouter(dependencies=[Depends(no_store)])  # every answer is one participant's, under their token

_TEMPLATES = {
    "consent": "study/consent.html",
    "samples": "study/samples.html",
    "practice": "participant.html",
    "condition": "participant.html",
    "questionnaire": "study/questionnaire.html",
    "break": "study/break.html",
    "thanks": "study/thanks.html",
}


@router.get("/p/{token}", response_class=HTMLResponse, include_in_schema=False)
def participant_page(token: str, request: Request, db: SessionDep) -> HTMLResponse:
    """Show the participant's stage. Only reads: a link preview (a chat app fetching the link)
    must not start anyone's study; the page's script starts it (POST .../start)."""
    try:
        participant = get_participant(db, token=token)
    except (NotFound, Gone) as exc:
        return pages.render(
            request, "study/unavailable.html", {"code": exc.code}, status_code=exc.status_code, headers=NO_STORE
        )
    now = utcnow()
    stage = study.stage_out(db, participant=participant, now=now)
    experiment = participant.experiment
    context: dict = {
        "token": token,
        "experiment": experiment,
        "stage": stage,
        "kind": stage.condition.kind if stage.condition else None,
        "classes": stage.condition.classes if stage.condition else [],
        "instructions_html": render_markdown(experiment.instructions),
    }
    if stage.kind == "consent":
        context["consent_summary"] = study.consent_summary(experiment)
        context["consent_html"] = render_markdown(experiment.consent_text)
    if stage.kind == "samples":
        context["samples"] = study.sample_videos(db, experiment_id=participant.experiment_id)
        context["anchor_groups"] = anchors.for_samples(db, experiment=experiment)
    if stage.condition is not None:  # the rating page's key (?) shows them again
        context["anchors"] = anchors.for_condition(
            db, experiment=experiment, kind=stage.condition.kind,
            n_classes=class_count(stage.condition.kind, stage.condition.classes),
        )
    left = flow.has_left(participant)  # the open flow has no thanks stage: who left gets the page anyway
    # Declined or turned away, through the link or not: the last page says so, with no "Step 11 of 11".
    context["left_as"] = flow.left_as(declined_at=participant.declined_at, turned_away_at=participant.turned_away_at)
    if stage.kind in ("consent", "thanks") or left:  # a self-enrolled participant's way out: codes, redirect
        context["completion"] = enrolment.completion(db, participant=participant)
        context["completion_redirect_s"] = enrolment.REDIRECT_S
    if stage.kind == "questionnaire" and stage.questionnaire:
        definition = questionnaires.load(stage.questionnaire)
        names = study.condition_names(db, participant=participant)
        context["questionnaire"] = definition
        context["options"] = {
            item.id: questionnaires.options_for(item, names)
            for item in definition.items
            if isinstance(item, questionnaires.ChoiceItem)
        }
    template = _TEMPLATES["thanks"] if left else _TEMPLATES[stage.kind]
    return pages.render(request, template, context, headers=NO_STORE)


@router.post("/api/participant/{token}/start", response_model=StageOut)
def start(token: str, db: WriterSessionDep) -> StageOut:
    """The participant opened their page: start their first stage and queue their runs.
    Idempotent: a repeat (a reload, a retry) changes nothing and answers the current stage."""
    participant = get_participant(db, token=token)
    now = utcnow()
    flow.start(db, participant=participant, now=now)
    return study.stage_out(db, participant=participant, now=now)


@router.get("/api/participant/{token}/stage", response_model=StageOut)
def get_stage(token: str, db: SessionDep) -> StageOut:
    participant = get_participant(db, token=token)
    return study.stage_out(db, participant=participant, now=utcnow())


@router.post("/api/participant/{token}/advance", response_model=StageOut)
def advance(token: str, body: AdvanceIn, db: WriterSessionDep) -> StageOut:
    """Move on from a stage whose end the server allows (samples, practice, a finished
    condition, a finished break). Retrying with the same `from_stage` changes nothing."""
    participant = get_participant(db, token=token)
    now = utcnow()
    flow.advance(db, participant=participant, from_index=body.from_stage, now=now)
    return study.stage_out(db, participant=participant, now=now)


@router.post("/api/participant/{token}/consent", response_model=StageOut)
def consent(token: str, body: ConsentIn, db: WriterSessionDep) -> StageOut:
    participant = get_participant(db, token=token)
    now = utcnow()
    study.give_consent(db, participant=participant, from_stage=body.from_stage, consent=body.consent, now=now)
    return study.stage_out(db, participant=participant, now=now)


@router.post("/api/participant/{token}/questionnaire", response_model=StageOut)
def submit_questionnaire(token: str, body: QuestionnaireIn, db: WriterSessionDep) -> StageOut:
    participant = get_participant(db, token=token)
    now = utcnow()
    study.submit_questionnaire(db, participant=participant, from_stage=body.from_stage, answers=body.answers, now=now)
    return study.stage_out(db, participant=participant, now=now)

