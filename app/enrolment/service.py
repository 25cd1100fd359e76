"""Self-enrolment for recruiting platforms (Prolific, MTurk): an experiment's link /join/{slug}.

A researcher opens the link with a cap on participants and the names of the URL parameters the
platform appends (the first one identifies the person, e.g. PROLIFIC_PID). Arriving through it
makes a participant with the balanced design's next condition order (the rule participants
added by hand follow: app.experiments.balancing.add_balanced_participant), stores the parameters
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
  The code is stored when they reach that page (app.enrolment.codes), and the export says it.
- A link for Prolific (`platform`) takes only ids in Prolific's format, 24 hexadecimal characters,
  stored lower-case: the same id typed or copied in capitals is the same person.
- Every platform session id a participant arrives with is kept (`Participant.session_ids`).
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

from app.enrolment.codes import EndingKind, current_ending, ending, record_ending
from app.errors import Conflict, ErrorCode, Invalid, NotFound, ServiceError, nothing_on_refusal
from app.experiments.balancing import add_balanced_participant
from app.models import EnrolmentLink, Experiment, Participant, Run, RunStatus
from app.participants import clock, flow
from app.vocabulary import EarlyEnd

# The parameters each platform appends to a study's URL; the first identifies the person.
PLATFORMS: dict[str, tuple[str, ...]] = {
    "prolific": ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID"),
    "mturk": ("workerId", "assignmentId", "hitId"),
}
Platform = Literal["", "prolific", "mturk"]  # "": not said (the link's parameters are the researcher's own)
PLATFORM_NAMES = {"prolific": "Prolific", "mturk": "MTurk", "": "Other"}
# The URL parameters that name one platform session (a Prolific submission, an MTurk assignment):
# a participant's second device or retaken submission brings another, and each one is kept.
SESSION_PARAMETERS = ("SESSION_ID", "assignmentId")
# A Prolific participant id: 24 hexadecimal characters (compared without regard to case).
_PROLIFIC_ID = re.compile(r"^[0-9a-fA-F]{24}$")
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
    platform: Platform = ""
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

    @field_validator("platform", mode="before")
    @classmethod
    def _platform_name(cls, value: Any) -> Any:
        if isinstance(value, str) and value.strip().lower() in ("", "other", "none"):
            return ""
        return value.strip().lower() if isinstance(value, str) else value

    @model_validator(mode="after")
    def _platform_id(self) -> LinkIn:
        if self.platform:
            id_name = PLATFORMS[self.platform][0]
            if self.parameters[0] != id_name:
                raise ValueError(
                    f"a {PLATFORM_NAMES[self.platform]} link's first URL parameter is {id_name}, the id "
                    f"{PLATFORM_NAMES[self.platform]} sends (it is {self.parameters[0]}); or choose Other as the platform (--platform other)"
                )
        return self

    @model_validator(mode="after")
    def _code_for_url(self) -> LinkIn:
        # The full code alone serves the open flow (check_flow decides by the experiment's flow).
        code = self.completion_code or self.full_code
        if self.completion_url and CODE_PLACEHOLDER in self.completion_url and not code:
            raise ValueError("the completion URL has {code} in it: give the completion code to put there")
        return self


FIELD_LABELS = {
    "cap": "Participants at most",
    "platform": "Platform",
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
            if field == "platform" and error["type"] == "literal_error":
                message = "choose Prolific, MTurk or Other"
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
    elif link.platform != data.platform and _has_enrolled(session, experiment.id):
        # The ids stored so far were taken under the old platform's rules (case, format).
        raise Conflict(
            "people have already enrolled through this link, so its platform can no longer change "
            f"(it is {PLATFORM_NAMES[link.platform]}); clone the experiment for another"
        )
    link.cap = data.cap
    link.platform = data.platform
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
    platform_names: dict[str, str]


def link_panel(session: Session, *, experiment: Experiment, base_url: str) -> LinkPanel:
    link = get_link(session, experiment_id=experiment.id)
    if link is None:
        values = {
            "cap": "", "platform": "prolific", "parameters": ", ".join(PLATFORMS["prolific"]),
            "completion_url": PROLIFIC_COMPLETION_URL,
            "completion_code": "", "declined_code": "", "failed_check_code": "", "full_code": "",
            "max_wait_minutes": "10",
        }  # fmt: skip
        return LinkPanel(None, None, values, PLATFORMS, PLATFORM_NAMES)
    values = {
        "cap": str(link.cap), "platform": link.platform, "parameters": ", ".join(link.parameters),
        "completion_url": link.completion_url or "",
        "completion_code": link.completion_code, "declined_code": link.declined_code,
        "failed_check_code": link.failed_check_code, "full_code": link.full_code,
        "max_wait_minutes": f"{link.max_wait_minutes:g}",
    }  # fmt: skip
    return LinkPanel(link, join_url(base_url, link), values, PLATFORMS, PLATFORM_NAMES)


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


def external_id_of(link: EnrolmentLink, raw: str) -> str:
    """The external id an arrival's id parameter stands for, by the link's platform: on a Prolific
    link 24 hexadecimal characters, lower-cased (an id copied in capitals is the same person);
    on any other link the value as sent. Invalid otherwise."""
    id_name = link.parameters[0]
    value = _clean_value(id_name, raw)
    if link.platform == "prolific":
        if not _PROLIFIC_ID.match(value):
            raise Invalid(
                f"the {id_name} in this link is not a Prolific ID (those are 24 characters, the digits 0-9 and "
                "the letters a-f): open the study from its page on Prolific, or check the ID you typed"
            )
        return value.lower()
    return value


def session_parameter(link: EnrolmentLink) -> str | None:
    """The link's URL parameter that names a platform session (SESSION_PARAMETERS), if it lists one."""
    return next((name for name in link.parameters[1:] if name in SESSION_PARAMETERS), None)


def _session_id(link: EnrolmentLink, params: Mapping[str, str]) -> str | None:
    """The arrival's platform session id, if it has one a platform could send. One that is not is
    left out here: it never keeps a participant from their session (a new arrival's parameters are
    checked, and refused, with the rest)."""
    name = session_parameter(link)
    value = (params.get(name) or "").strip() if name else ""
    return value if value and len(value) <= MAX_VALUE_LENGTH and _VALUE.match(value) else None


def _note_session(session: Session, participant: Participant, session_id: str | None) -> None:
    """Keep a session id the participant had not come with before (commits); nothing else changes."""
    if session_id is None or session_id in (participant.session_ids or []):
        return
    # Two devices arriving at once: the row lock (PostgreSQL; SQLite has one writer) keeps both ids.
    session.refresh(participant, attribute_names=["session_ids"], with_for_update=True)
    if session_id not in (participant.session_ids or []):
        participant.session_ids = [*(participant.session_ids or []), session_id]  # a new list: JSON columns see it
    session.commit()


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
    external_id = external_id_of(link, raw_id)
    session_id = _session_id(link, params)
    existing = _find(session, link.experiment_id, external_id)
    if existing is not None:
        _note_session(session, existing, session_id)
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
            _note_session(session, existing, session_id)
            return Arrival(existing, created=False)
        raise StudyFull("this study is full")
    try:
        participant = add_balanced_participant(
            session, experiment=experiment, rng=rng or random.SystemRandom(), external_id=external_id,
            url_params=url_params,
        )
        participant.session_ids = [session_id] if session_id else None
        session.commit()
    except IntegrityError:
        # The same id arrived at the same moment and was stored first: that one is theirs (and
        # the place this request took is given back with the rollback).
        session.rollback()
        existing = _find(session, link.experiment_id, external_id)
        if existing is None:
            raise
        _note_session(session, existing, session_id)
        return Arrival(existing, created=False)
    return Arrival(participant, created=True)


def decline(session: Session, *, participant: Participant, from_stage: int, now: datetime) -> None:
    """The participant declines consent: they leave the study for its last page, where they see
    the declined code, their runs go back to waiting, and their place is freed (commits). A retry
    changes nothing.

    Only who came through the enrolment link can: the consent page offers it to them alone, and
    what it is for is theirs: the platform's declined code and redirect, the link's place. One the
    researcher added by hand (a lab participant with a link of their own) has neither, and tells
    the researcher instead: Conflict `decline_not_offered`, nothing changed."""
    if participant.declined_at is not None:
        return
    if participant.external_id is None:
        raise Conflict(
            "declining consent here is for participants who came through the study's enrolment link: "
            "a participant added by the researcher tells the researcher instead",
            code=ErrorCode.decline_not_offered,
        )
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
    record_ending(session, participant=participant)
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


def stored_or_current(session: Session, *, participant: Participant, link: EnrolmentLink) -> tuple[EndingKind, str]:
    """The ending stored when the participant reached their last page (app.enrolment.codes); for
    one who reached it before codes were stored, what the link's settings give now."""
    if participant.code_kind is not None:
        return participant.code_kind, participant.code_shown or ""  # type: ignore[return-value]
    return current_ending(session, participant=participant, link=link)


def completion(session: Session, *, participant: Participant) -> Completion | None:
    """The ending of a participant who came through the link; None for one added by hand."""
    if participant.external_id is None:
        return None
    link = get_link(session, experiment_id=participant.experiment_id)
    if link is None:
        return None
    kind, code = stored_or_current(session, participant=participant, link=link)
    return Completion(
        code=code, declined=kind == "declined", redirect_url=completion_url(link.completion_url, code),
        failed_checks=kind == "failed_checks", full=kind == "full",
    )  # fmt: skip


# --- the export: every table with a row per participant gets these columns ------------------------

# sessions.csv's columns of how each participant's study ended (`ending_values`), before `export_columns`.
ENDING_COLUMNS = ["arrived_at", "turned_away_at", "finished_at", "code_shown", "code_kind", "session_ids"]


def ending_values(
    link: EnrolmentLink | None, *, external_id: str | None, created_at: datetime, declined_at: datetime | None,
    turned_away_at: datetime | None, finished_at: datetime | None, failed_checks: bool, code_shown: str | None,
    code_kind: str | None, session_ids: list[str] | None,
) -> list[Any]:
    """One participant's values for ENDING_COLUMNS: when they arrived through the link, were turned
    away or reached the last page, the code that page showed them as stored when they reached it
    (blank until then, and for who was added by hand), and their platform session ids, `a;b`.
    `finished_at`: reached the last page without leaving early."""
    if external_id is None or link is None:
        return [None, turned_away_at, finished_at, None, None, None]
    sessions = ";".join(session_ids or []) or None
    if code_kind is not None:
        return [created_at, turned_away_at, finished_at, code_shown or None, code_kind, sessions]
    if declined_at is None and turned_away_at is None and finished_at is None:
        return [created_at, None, None, None, None, sessions]  # still in the study: no code shown yet
    # Reached the last page before codes were stored (migration 0008): the rule, with today's settings.
    kind, code = ending(
        link, declined=declined_at is not None, full=turned_away_at is not None,
        failed_checks=failed_checks and declined_at is None and turned_away_at is None,
    )  # fmt: skip
    return [created_at, turned_away_at, finished_at, code or None, kind, sessions]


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
