"""Self-enrolment for recruiting platforms (Prolific, MTurk): an experiment's link /join/{slug}.

A researcher opens the link with a cap on participants and the names of the URL parameters the
platform appends (the first one identifies the person, e.g. PROLIFIC_PID). Arriving through it
makes a participant with the balanced design's next condition order (the rule participants
added by hand follow: app.experiments.researcher.add_balanced_participant), stores the parameters
with them, and sends them to their own page, /p/{token}.

- The same external id arriving again (a reload, another tab, a second device) goes back to its
  own participant, even once the link is closed or full; two arrivals racing with one id make
  one participant (the unique constraint on experiment and external id settles it).
- The cap holds under concurrent arrivals: a place is taken by one conditional UPDATE of the
  link's `enrolled` count, in the transaction that makes the participant. On PostgreSQL the
  UPDATE locks the link's row, so arrivals also take turns at choosing their condition order.
- A participant who declines consent leaves the study (its thanks page, with the declined
  code) and gives their place back.
- The thanks page shows the completion code and sends them on to the completion URL, with
  "{code}" in it replaced by the code (Prolific: https://app.prolific.com/submissions/complete?cc={code}).
  Who failed the attention checks (app.raters.attention) gets the failed-check code instead.
"""

from __future__ import annotations

import random
import re
import secrets
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Literal
from urllib.parse import quote, urlsplit

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.errors import Conflict, Invalid, NotFound, ServiceError, nothing_on_refusal
from app.experiments.researcher import add_balanced_participant
from app.models import EnrolmentLink, Experiment, Participant, Run, RunStatus
from app.participants import clock, flow
from app.raters import attention
from app.vocabulary import EarlyEnd

# The parameters each platform appends to a study's URL; the first identifies the person.
PLATFORMS: dict[str, tuple[str, ...]] = {
    "prolific": ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID"),
    "mturk": ("workerId", "assignmentId", "hitId"),
}
PROLIFIC_COMPLETION_URL = "https://app.prolific.com/submissions/complete?cc={code}"
CODE_PLACEHOLDER = "{code}"
REDIRECT_S = 5  # the thanks page shows the code this long before it goes to the completion URL
MAX_CAP = 100_000
MAX_PARAMETERS = 10
MAX_VALUE_LENGTH = 200
_PARAMETER_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,63}$")
_CODE = re.compile(r"^[A-Za-z0-9_-]*$")
# An id or parameter value: what platforms send (hex ids, numbers, letters), never markup or controls.
_VALUE = re.compile(r"^[A-Za-z0-9_.:@+-]+$")


class StudyFull(ServiceError):
    status_code = 409


class StudyClosed(ServiceError):
    status_code = 410


class LinkIn(BaseModel):
    """The enrolment link's settings, as the experiment page's form and the CLI send them."""

    model_config = ConfigDict(extra="forbid", str_strip_whitespace=True)

    cap: int = Field(ge=1, le=MAX_CAP)
    # Names of the URL parameters to store, the participant's id first; text is split at commas.
    parameters: list[str] = Field(min_length=1, max_length=MAX_PARAMETERS)
    completion_url: str | None = Field(default=None, max_length=2000)
    completion_code: str = Field(default="", max_length=100)
    declined_code: str = Field(default="", max_length=100)
    failed_check_code: str = Field(default="", max_length=100)  # empty: the completion code
    full_code: str = Field(default="", max_length=100)  # turned away over capacity; empty: the declined code
    # How long someone may wait for clips before their first label (app.participants.admission).
    max_wait_minutes: float = Field(default=10.0, gt=0, le=24 * 60)

    @field_validator("parameters", mode="before")
    @classmethod
    def _split(cls, value: Any) -> Any:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @field_validator("parameters")
    @classmethod
    def _names(cls, value: list[str]) -> list[str]:
        for name in value:
            if not _PARAMETER_NAME.match(name):
                raise ValueError(
                    f"{name!r} is not a parameter name: letters, digits and _, starting with a letter"
                )
        if len(set(value)) != len(value):
            raise ValueError("each parameter name once")
        return value

    @field_validator("completion_url")
    @classmethod
    def _url(cls, value: str | None) -> str | None:
        if not value:
            return None
        parts = urlsplit(value)
        if parts.scheme not in ("https", "http") or not parts.netloc or any(c.isspace() for c in value):
            raise ValueError("must be a web address starting with https:// (e.g. Prolific's completion URL)")
        return value

    @field_validator("completion_code", "declined_code", "failed_check_code", "full_code")
    @classmethod
    def _code(cls, value: str) -> str:
        if not _CODE.match(value):
            raise ValueError("a code is letters, digits, - and _ only")
        return value

    @field_validator("max_wait_minutes", mode="before")
    @classmethod
    def _default_wait(cls, value: Any) -> Any:
        return 10.0 if isinstance(value, str) and not value.strip() else value  # a form left empty

    @model_validator(mode="after")
    def _code_for_url(self) -> LinkIn:
        # The full code alone serves the open flow (check_flow decides by the experiment's flow).
        code = self.completion_code or self.full_code
        if self.completion_url and CODE_PLACEHOLDER in self.completion_url and not code:
            raise ValueError("the completion URL has {code} in it: give the completion code to put there")
        return self


FIELD_LABELS = {
    "cap": "Participants at most",
    "parameters": "URL parameters",
    "completion_url": "Completion URL",
    "completion_code": "Completion code",
    "declined_code": "Code for who declines consent",
    "failed_check_code": "Code for who fails the attention checks",
    "full_code": "Code for who arrives while the study is full (no clips for them in time)",
    "max_wait_minutes": "Longest wait for clips before the first label (minutes)",
}


def parse_link(data: Mapping[str, Any]) -> LinkIn:
    """Validated link settings; Invalid naming each field that is wrong (nothing is stored)."""
    try:
        return LinkIn.model_validate(dict(data))
    except ValidationError as exc:
        problems = []
        for error in exc.errors():
            field = str(error["loc"][0]) if error["loc"] else ""
            message = str(error["msg"]).removeprefix("Value error, ")
            problems.append(f"{FIELD_LABELS.get(field, field or 'link')}: {message}" if field else message)
        raise Invalid("; ".join(problems)) from None


def new_slug() -> str:
    """An unguessable link name: 16 random bytes (128 bits), URL-safe."""
    return secrets.token_urlsafe(16)


# --- the researcher's side ---------------------------------------------------------------------


def get_link(session: Session, *, experiment_id: int) -> EnrolmentLink | None:
    return session.scalar(select(EnrolmentLink).where(EnrolmentLink.experiment_id == experiment_id))


@nothing_on_refusal
def open_link(session: Session, *, experiment: Experiment, data: LinkIn, now: datetime) -> EnrolmentLink:
    """Make and open the experiment's enrolment link, or change the settings of the one it has
    (the same slug; open or closed as it was) (commits). Its URL parameters are fixed once
    someone has enrolled: the export's columns follow them."""
    if experiment.archived:
        raise Conflict("this experiment is archived; unarchive it to open its enrolment link")
    check_flow(experiment, data)
    link = get_link(session, experiment_id=experiment.id)
    if link is None:
        link = EnrolmentLink(experiment_id=experiment.id, slug=new_slug(), enrolled=0, is_open=True, created_at=now)
        session.add(link)
    elif link.parameters != data.parameters and _has_enrolled(session, experiment.id):
        raise Conflict(
            "people have already enrolled through this link, so its URL parameters can no longer change "
            f"(they are {', '.join(link.parameters)}); clone the experiment for another set"
        )
    link.cap = data.cap
    link.parameters = list(data.parameters)
    link.completion_url = data.completion_url
    link.completion_code = data.completion_code
    link.declined_code = data.declined_code
    link.failed_check_code = data.failed_check_code
    link.full_code = data.full_code
    link.max_wait_minutes = data.max_wait_minutes
    link.updated_at = now
    session.commit()
    return link


def check_flow(experiment: Experiment, data: LinkIn) -> None:
    """Invalid for settings the experiment's flow never uses. The open flow has no consent and no
    end: its participants see a code and the completion URL only when turned away (the full code)."""
    needs_code = bool(data.completion_url and CODE_PLACEHOLDER in data.completion_url)
    if experiment.flow != "open":
        if needs_code and not data.completion_code:
            raise Invalid("Completion URL: it has {code} in it: give the completion code to put there")
        return
    never_shown = ("completion_code", "declined_code", "failed_check_code")
    unused = [FIELD_LABELS[name] for name in never_shown if getattr(data, name)]
    if unused:
        raise Invalid(
            "this experiment uses the open flow (one untimed condition, no consent, no last page), "
            f"so its participants never see these: {', '.join(unused)}. Leave them empty, or switch "
            "the experiment to the study flow for a crowd study with completion codes"
        )
    if needs_code and not data.full_code:
        raise Invalid(
            "this experiment uses the open flow: only who is turned away (the study is full) reaches "
            "the completion URL, and it has {code} in it: give the code for who arrives while the "
            "study is full, or a URL without {code}"
        )


@nothing_on_refusal
def set_open(session: Session, *, experiment: Experiment, is_open: bool, now: datetime) -> EnrolmentLink:
    """Close the link (arrivals see "this study is closed"; who enrolled can still come back), or
    reopen it with its settings (commits)."""
    link = get_link(session, experiment_id=experiment.id)
    if link is None:
        raise NotFound("this experiment has no enrolment link yet")
    if is_open and experiment.archived:
        raise Conflict("this experiment is archived; unarchive it to open its enrolment link")
    link.is_open = is_open
    link.updated_at = now
    session.commit()
    return link


def _has_enrolled(session: Session, experiment_id: int) -> bool:
    return (
        session.scalar(
            select(Participant.id)
            .where(Participant.experiment_id == experiment_id, Participant.external_id.is_not(None))
            .limit(1)
        )
        is not None
    )


def join_url(base_url: str, link: EnrolmentLink) -> str:
    return f"{base_url.rstrip('/')}/join/{link.slug}"


@dataclass(frozen=True)
class LinkPanel:
    """The experiment page's enrolment section: the link (None until first opened), its URL, and
    its form's values (the link's settings, or Prolific's for a new one)."""

    link: EnrolmentLink | None
    url: str | None
    values: dict[str, str]
    platforms: dict[str, tuple[str, ...]]


def link_panel(session: Session, *, experiment: Experiment, base_url: str) -> LinkPanel:
    link = get_link(session, experiment_id=experiment.id)
    if link is None:
        values = {
            "cap": "", "parameters": ", ".join(PLATFORMS["prolific"]), "completion_url": PROLIFIC_COMPLETION_URL,
            "completion_code": "", "declined_code": "", "failed_check_code": "", "full_code": "",
            "max_wait_minutes": "10",
        }  # fmt: skip
        return LinkPanel(None, None, values, PLATFORMS)
    values = {
        "cap": str(link.cap), "parameters": ", ".join(link.parameters), "completion_url": link.completion_url or "",
        "completion_code": link.completion_code, "declined_code": link.declined_code,
        "failed_check_code": link.failed_check_code, "full_code": link.full_code,
        "max_wait_minutes": f"{link.max_wait_minutes:g}",
    }  # fmt: skip
    return LinkPanel(link, join_url(base_url, link), values, PLATFORMS)


# --- arriving ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Arrival:
    participant: Participant
    created: bool  # False: this external id had enrolled before


def _find(session: Session, experiment_id: int, external_id: str) -> Participant | None:
    return session.scalar(
        select(Participant).where(Participant.experiment_id == experiment_id, Participant.external_id == external_id)
    )


def _clean_value(name: str, value: str) -> str:
    value = value.strip()
    if len(value) > MAX_VALUE_LENGTH or not _VALUE.match(value):
        raise Invalid(f"the {name} in this link is not one a recruiting platform sends")
    return value


@nothing_on_refusal
def enrol(
    session: Session, *, slug: str, params: Mapping[str, str], now: datetime, rng: random.Random | None = None
) -> Arrival:
    """The participant for this arrival: theirs if the external id enrolled before, else a new
    one in a free place (commits). NotFound for an unknown link, Invalid without the id
    parameter, StudyClosed, StudyFull."""
    link = session.scalar(select(EnrolmentLink).where(EnrolmentLink.slug == slug))
    if link is None:
        raise NotFound("there is no study at this link")
    id_name = link.parameters[0]
    raw_id = (params.get(id_name) or "").strip()
    if not raw_id:
        raise Invalid(f"this link needs your {id_name}: open it from the recruiting platform's study page")
    external_id = _clean_value(id_name, raw_id)
    existing = _find(session, link.experiment_id, external_id)
    if existing is not None:
        return Arrival(existing, created=False)
    url_params = {
        name: _clean_value(name, params[name]) for name in link.parameters if (params.get(name) or "").strip()
    }
    experiment = session.get(Experiment, link.experiment_id)
    assert experiment is not None
    if not link.is_open or experiment.archived:
        raise StudyClosed("this study is not taking new participants now")
    taken = session.execute(
        update(EnrolmentLink)
        .where(EnrolmentLink.id == link.id, EnrolmentLink.is_open.is_(True), EnrolmentLink.enrolled < EnrolmentLink.cap)
        .values(enrolled=EnrolmentLink.enrolled + 1)
        .execution_options(synchronize_session=False)
    )
    if taken.rowcount != 1:
        session.rollback()
        existing = _find(session, link.experiment_id, external_id)  # the last place went to this id, racing
        if existing is not None:
            return Arrival(existing, created=False)
        raise StudyFull("this study is full")
    try:
        participant = add_balanced_participant(
            session, experiment=experiment, rng=rng or random.SystemRandom(), external_id=external_id,
            url_params=url_params,
        )
        session.commit()
    except IntegrityError:
        # The same id arrived at the same moment and was stored first: that one is theirs (and
        # the place this request took is given back with the rollback).
        session.rollback()
        existing = _find(session, link.experiment_id, external_id)
        if existing is None:
            raise
        return Arrival(existing, created=False)
    return Arrival(participant, created=True)


def decline(session: Session, *, participant: Participant, from_stage: int, now: datetime) -> None:
    """The participant declines consent: they leave the study for its last page, where they see
    the declined code, their runs go back to waiting, and a self-enrolled participant's place
    is freed (commits). A retry changes nothing."""
    if participant.declined_at is not None:
        return
    state = flow.current_state(session, participant=participant)
    if state.stage.kind != "consent" or state.stage.index != from_stage:
        raise Conflict("consent can only be declined on the consent page, before the study begins")
    participant.declined_at = now
    _leave(session, participant=participant, now=now)


def turn_away(session: Session, *, participant: Participant, now: datetime) -> None:
    """Over capacity (app.participants.admission): the participant waited longer than the link's
    max_wait_minutes for clips before giving a label, so they leave for the last page with the
    "study is full right now" code; runs and place are given back as on a decline (commits)."""
    if participant.turned_away_at is not None or participant.declined_at is not None:
        return
    for assignment in participant.assignments:
        if assignment.started_at is not None and assignment.finished_at is None:
            clock.cut_short(assignment, EarlyEnd.turned_away, now)
            clock.end_pause(assignment, now)
            assignment.finished_at = now
    participant.turned_away_at = now
    _leave(session, participant=participant, now=now)


def _leave(session: Session, *, participant: Participant, now: datetime) -> None:
    stages = flow.stages_of(session, participant)
    participant.stage_index = stages[-1].index  # the thanks page, with its code
    participant.stage_started_at = now
    run_ids = [a.run_id for a in participant.assignments]
    session.execute(
        update(Run)
        # Trained a little or not, a queued run waits for nobody; a running one's worker lets it go.
        .where(Run.id.in_(run_ids), Run.status == RunStatus.queued.value)
        .values(status=RunStatus.waiting.value)
        .execution_options(synchronize_session=False)
    )
    if participant.external_id is not None:
        session.execute(
            update(EnrolmentLink)
            .where(EnrolmentLink.experiment_id == participant.experiment_id, EnrolmentLink.enrolled > 0)
            .values(enrolled=EnrolmentLink.enrolled - 1)
            .execution_options(synchronize_session=False)
        )
    session.commit()


# --- the end: codes and the way back to the platform --------------------------------------------


@dataclass(frozen=True)
class Completion:
    """What a self-enrolled participant's last page shows: their code, and where it sends them."""

    code: str  # empty: the researcher set none for this ending
    declined: bool
    redirect_url: str | None
    failed_checks: bool = False  # below the experiment's attention-check threshold
    full: bool = False  # turned away over capacity: the study is full right now


def completion_url(template: str | None, code: str) -> str | None:
    """The completion URL with "{code}" replaced by the (URL-quoted) code; None without a URL, or
    when it needs a code and there is none."""
    if not template:
        return None
    if CODE_PLACEHOLDER in template:
        return template.replace(CODE_PLACEHOLDER, quote(code, safe="")) if code else None
    return template


EndingKind = Literal["completion", "declined", "failed_checks", "full"]


def ending(link: EnrolmentLink, *, declined: bool, full: bool, failed_checks: bool) -> tuple[EndingKind, str]:
    """Which ending a participant's last page shows, and its code (empty: none set). The one rule
    for the page and the export's `code_kind` and `code_shown`."""
    if full:
        return "full", link.full_code or link.declined_code  # none set: as if they had not taken part
    if declined:
        return "declined", link.declined_code
    if failed_checks:
        return "failed_checks", link.failed_check_code or link.completion_code  # none set: checks are only reported
    return "completion", link.completion_code


def completion(session: Session, *, participant: Participant) -> Completion | None:
    """The ending of a participant who came through the link; None for one added by hand."""
    if participant.external_id is None:
        return None
    link = get_link(session, experiment_id=participant.experiment_id)
    if link is None:
        return None
    declined = participant.declined_at is not None
    full = participant.turned_away_at is not None
    failed = not declined and not full and attention.result_for(session, participant=participant).failed
    _, code = ending(link, declined=declined, full=full, failed_checks=failed)
    return Completion(
        code=code, declined=declined, redirect_url=completion_url(link.completion_url, code), failed_checks=failed,
        full=full,
    )


# --- the export: every table with a row per participant gets these columns ------------------------

# sessions.csv's columns of how each participant's study ended (`ending_values`), before `export_columns`.
ENDING_COLUMNS = ["arrived_at", "turned_away_at", "finished_at", "code_shown", "code_kind"]


def ending_values(
    link: EnrolmentLink | None, *, external_id: str | None, created_at: datetime, declined_at: datetime | None,
    turned_away_at: datetime | None, finished_at: datetime | None, failed_checks: bool,
) -> list[Any]:
    """One participant's values for ENDING_COLUMNS: when they arrived through the link, were turned
    away or reached the last page, and the code that page showed them (blank until they reach it,
    and for who was added by hand). `finished_at`: reached the last page without leaving early."""
    if external_id is None or link is None:
        return [None, turned_away_at, finished_at, None, None]
    if declined_at is None and turned_away_at is None and finished_at is None:
        return [created_at, None, None, None, None]  # still in the study: no code shown yet
    kind, code = ending(
        link, declined=declined_at is not None, full=turned_away_at is not None,
        failed_checks=failed_checks and declined_at is None and turned_away_at is None,
    )  # fmt: skip
    return [created_at, turned_away_at, finished_at, code, kind]



def export_columns(session: Session, *, experiment_id: int) -> list[str]:
    """`external_id`, `declined_at`, then `url_<name>` for each of the link's URL parameters."""
    link = get_link(session, experiment_id=experiment_id)
    return ["external_id", "declined_at", *(f"url_{name}" for name in (link.parameters if link else []))]


def export_values(
    columns: list[str], *, external_id: str | None, url_params: Mapping[str, str] | None, declined_at: datetime | None
) -> list[Any]:
    """One participant's values for `export_columns`."""
    params = url_params or {}
    return [external_id, declined_at, *(params.get(c.removeprefix("url_")) for c in columns[2:])]
