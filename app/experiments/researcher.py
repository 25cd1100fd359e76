"""The researcher's changes: create, edit, clone and archive experiments; sample videos; participants."""

from __future__ import annotations

import itertools
import json
import random
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator
from sqlalchemy import func, select
from sqlalchemy.orm import Session, defer

from app.conditions import (
    MAX_CLASSES,
    Condition,
    PreferenceCondition,
    RatingCondition,
    dump_conditions,
    parse_conditions,
)
from app.errors import Conflict, Invalid, NotFound, nothing_on_refusal
from app.experiments.experiments import assign, create_participant, create_run, edit_refusal, env_kwargs_problem
from app.experiments.trainer_settings import TrainerConfigError, check_nesting, check_trainer_config
from app.experiments.uploads import video_problem
from app.models import Assignment, Clip, Experiment, Label, Participant, ResearcherAccount, Run, RunStatus, SampleVideo
from app.raters import attention
from app.raters.attention import MAX_ATTENTION_SHARE
from app.raters.repeats import MAX_REPEAT_SHARE
from app.runs import service as runs
from app.schemas import holds_nul
from app.vocabulary import (
    DEFAULT_SEGMENT_SECONDS,
    PREFERENCE,
    RATING,
    ConditionState,
    active_time,
    answered,
    condition_name,
    count_given,
    count_skips,
    current_end,
)

AnyCondition = RatingCondition | PreferenceCondition

MAX_CONDITIONS = 4  # condition slots on the form; 4! = 24 orders to balance
MAX_PARTICIPANTS_AT_ONCE = 500
# Fields whose change alters what the trainer does with a run once it has begun.
TRAINING_FIELDS = (
    "env_id", "env_kwargs", "segment_seconds", "segment_steps", "total_steps", "queue_size", "retrain_every",
    "query_selection", "trainer_config",
)


class FormErrors(Exception):
    """Form input that does not validate: field name -> message. Nothing was stored."""

    def __init__(self, errors: dict[str, str]) -> None:
        super().__init__("; ".join(f"{k}: {v}" for k, v in errors.items()))
        self.errors = errors


# --- the experiment form --------------------------------------------------------------------


def check_env_id(env_id: str) -> Any:
    """The gymnasium spec of a registered MuJoCo env id, else ValueError with gymnasium's reason."""
    import gymnasium  # deferred: registering envs costs a little, and only this form needs it

    from app.environments import is_mujoco_env, register_envs

    register_envs()
    try:
        spec = gymnasium.spec(env_id)
    except gymnasium.error.Error as exc:
        raise ValueError(f"unknown gymnasium environment: {exc}") from None
    if not is_mujoco_env(env_id, spec.entry_point):
        raise ValueError(f"{env_id} is not a MuJoCo environment; clips are rendered from MuJoCo states")
    return spec


def check_env(env_id: str, env_kwargs: Mapping[str, Any]) -> Any:
    """The form's checks of the env, for input from elsewhere (the CLI): ValueError if the id is
    not a registered MuJoCo env or its options are not ones it takes, with values it takes; else
    its gymnasium spec."""
    spec = check_env_id(env_id)
    problem = env_kwargs_problem(env_id, spec, env_kwargs)
    if problem:
        raise ValueError(problem)
    return spec


class ExperimentIn(BaseModel):
    """A validated experiment configuration, as the create and edit forms send it."""

    model_config = ConfigDict(extra="forbid", str_strip_whitespace=True)

    name: str = Field(min_length=1, max_length=200)
    env_id: str = Field(min_length=1, max_length=100)
    env_kwargs: dict[str, Any] = Field(default_factory=dict)
    instructions: str = Field(default="", max_length=20_000)
    # Markdown for the consent page, beside the summary the app writes: ethics approval, pay, duration, contact.
    consent_text: str = Field(default="", max_length=20_000)
    # Told apart by `kind`, so a bad condition gets one error (not one per kind it is not).
    conditions: list[Condition] = Field(min_length=1, max_length=MAX_CONDITIONS)
    segment_seconds: float = Field(default=DEFAULT_SEGMENT_SECONDS, ge=0.2, le=10)
    condition_minutes: float = Field(default=30.0, gt=0, le=240)
    break_minutes: float = Field(default=10.0, ge=0, le=120)
    practice_queries: int = Field(default=3, ge=0, le=50)
    total_steps: int = Field(default=4_000_000, ge=1_000, le=1_000_000_000)
    queue_size: int = Field(default=10, ge=1, le=1_000)
    retrain_every: int = Field(default=10, ge=1, le=100_000)
    query_selection: Literal["disagreement", "entropy", "uniform"] = "disagreement"
    ground_truth_meaningful: bool = True
    flow: Literal["study", "open"] = "study"
    # Advanced: clips of a fixed number of env steps instead of seconds, and the trainer's own
    # settings (PPO, reward model, rendering), checked by app.experiments.trainer_settings.
    segment_steps: int | None = Field(default=None, ge=2, le=10_000)
    trainer_config: dict[str, Any] = Field(default_factory=dict)
    # Rater consistency (app.raters.repeats): the share of queries that re-show a clip.
    repeat_share: float = Field(default=0.0, ge=0, le=MAX_REPEAT_SHARE)
    repeats_train: bool = False
    # Attention checks (app.raters.attention): the share of queries that are checks, and the
    # share of checks to pass (None: checks are only measured).
    attention_share: float = Field(default=0.0, ge=0, le=MAX_ATTENTION_SHARE)
    attention_min_pass_rate: float | None = Field(default=None, ge=0, le=1)

    @field_validator("env_kwargs", mode="before")
    @classmethod
    def _kwargs_json(cls, value: Any) -> Any:
        if isinstance(value, str):
            text = value.strip() or "{}"
            try:
                value = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ValueError(f"not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
            except RecursionError:
                raise ValueError("nested far too deep; an option is a number, true/false, text or a short list") from None
            if not isinstance(value, dict):
                raise ValueError('must be a JSON object, e.g. {"terminate_when_unhealthy": false}')
        return value

    @field_validator("segment_steps", "attention_min_pass_rate", mode="before")
    @classmethod
    def _steps_blank(cls, value: Any) -> Any:
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("trainer_config", mode="before")
    @classmethod
    def _trainer_json(cls, value: Any) -> Any:
        if isinstance(value, str):
            try:
                value = json.loads(value.strip() or "{}")
            except json.JSONDecodeError as exc:
                raise ValueError(f"not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
            except RecursionError:
                raise ValueError("nested far too deep; a setting is a number, true/false, text or a list") from None
        try:
            check_nesting(value)  # before anything walks it by recursion
        except TrainerConfigError as exc:
            raise ValueError(str(exc)) from None
        return value

    @field_validator("trainer_config")
    @classmethod
    def _trainer_accepts(cls, value: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        env_id = info.data.get("env_id")
        if env_id is None:
            return value  # the env id has its own error
        try:
            return check_trainer_config(value, env_id=env_id)
        except TrainerConfigError as exc:
            raise ValueError(str(exc)) from None

    @field_validator("conditions")
    @classmethod
    def _distinct(cls, value: list[AnyCondition]) -> list[AnyCondition]:
        names = [c.name for c in value]
        if len(set(names)) != len(names):
            raise ValueError("each condition must differ (two rating conditions need different numbers of classes)")
        return value

    @field_validator("*")
    @classmethod
    def _no_nul(cls, value: Any) -> Any:
        # PostgreSQL refuses NUL in text: refused here, so both databases take the same experiments.
        if holds_nul(value):
            raise ValueError("must not hold a NUL character (\\0), which cannot be stored")
        return value


# Form field -> the label it has on the page, for messages.
FIELD_LABELS = {
    "name": "Name",
    "env_id": "Environment id",
    "env_kwargs": "Environment options",
    "instructions": "Task instructions",
    "consent_text": "Consent text",
    "conditions": "Conditions",
    "segment_seconds": "Clip length",
    "condition_minutes": "Condition length",
    "break_minutes": "Break",
    "practice_queries": "Practice queries",
    "total_steps": "Training steps per run",
    "queue_size": "Query batch size",
    "retrain_every": "Retrain every",
    "query_selection": "Query selection",
    "ground_truth_meaningful": "Ground truth",
    "flow": "Flow",
    "segment_steps": "Clip length in steps",
    "trainer_config": "Trainer settings",
    "repeat_share": "Re-shown clips",
    "repeats_train": "Train on re-shown clips",
    "attention_share": "Attention checks",
    "attention_min_pass_rate": "Checks to pass",
}


def _message(error: Mapping[str, Any]) -> str:
    message = str(error["msg"])
    return message.removeprefix("Value error, ")


def _parse_condition_slot(form: Mapping[str, str], i: int) -> AnyCondition | None:
    kind = (form.get(f"condition_{i}_kind") or "").strip()
    if kind == "":
        return None
    if kind == PREFERENCE:
        return PreferenceCondition()
    if kind != RATING:
        raise ValueError(f"unknown kind of condition {kind!r}")
    raw_n = (form.get(f"condition_{i}_n_classes") or "").strip()
    try:
        n = int(raw_n)
    except ValueError:
        raise ValueError(f"number of classes must be a whole number from 2 to {MAX_CLASSES}") from None
    if not 2 <= n <= MAX_CLASSES:
        raise ValueError(f"number of classes must be from 2 to {MAX_CLASSES}, not {n}")
    text = form.get(f"condition_{i}_class_labels") or ""
    labels = tuple(part.strip() for part in text.split(",")) if text.strip() else ()
    try:
        return RatingCondition(n_classes=n, class_labels=labels)
    except ValidationError as exc:
        raise ValueError("; ".join(_message(e) for e in exc.errors())) from None


_FORM_ORDER = ["name", "env_id", "env_kwargs", "instructions", "consent_text", "ground_truth_meaningful", "conditions"] + [
    f"condition_{i}" for i in range(MAX_CONDITIONS)
] + ["flow", "condition_minutes", "break_minutes", "practice_queries", "segment_seconds", "total_steps",
     "queue_size", "retrain_every", "query_selection", "repeat_share", "repeats_train", "attention_share",
     "attention_min_pass_rate", "segment_steps", "trainer_config"]


def _form_position(item: tuple[str, str]) -> int:
    return _FORM_ORDER.index(item[0]) if item[0] in _FORM_ORDER else len(_FORM_ORDER)


def parse_experiment_form(form: Mapping[str, str]) -> ExperimentIn:
    """Validate the experiment form (field name -> text); raises FormErrors with every problem."""
    errors: dict[str, str] = {}
    conditions: list[AnyCondition] = []
    for i in range(MAX_CONDITIONS):
        try:
            condition = _parse_condition_slot(form, i)
        except ValueError as exc:
            errors[f"condition_{i}"] = str(exc)
            continue
        if condition is not None:
            conditions.append(condition)
    if not conditions and not errors:
        errors["conditions"] = "choose at least one condition"
    data: dict[str, Any] = {
        key: form[key]
        for key in FIELD_LABELS
        if key in form and key not in ("conditions", "ground_truth_meaningful", "repeats_train")
    }
    data["conditions"] = conditions
    data["ground_truth_meaningful"] = form.get("ground_truth_meaningful") in ("on", "true", "1", "yes")
    data["repeats_train"] = form.get("repeats_train") in ("on", "true", "1", "yes")
    try:
        parsed = ExperimentIn.model_validate(data)
    except ValidationError as exc:
        for error in exc.errors():
            key = str(error["loc"][0]) if error["loc"] else "form"
            if key == "conditions" and conditions == [] and errors:
                continue  # the slots already say what is wrong
            errors.setdefault(key, _message(error))
        parsed = None
    env_id = (form.get("env_id") or "").strip()
    if env_id and "env_id" not in errors:
        try:
            spec = check_env_id(env_id)
        except ValueError as exc:
            errors["env_id"] = str(exc)
        else:
            problem = env_kwargs_problem(env_id, spec, parsed.env_kwargs if parsed is not None else {})
            if problem:
                errors["env_kwargs"] = problem
    if errors or parsed is None:
        raise FormErrors(dict(sorted((errors or {"form": "the form is incomplete"}).items(), key=_form_position)))
    return parsed


def form_values(experiment: Experiment | None) -> dict[str, Any]:
    """The form's initial field values: an experiment's, or the defaults for a new one."""
    if experiment is None:
        defaults = ExperimentIn.model_fields
        values: dict[str, Any] = {
            key: ("" if info.default is None or callable(info.default) else info.default)
            for key, info in defaults.items()
            if key not in ("conditions", "env_kwargs", "trainer_config")
        }
        values.update(name="", env_id="HalfCheetah-v5", env_kwargs="{}", instructions="", consent_text="", trainer_config="{}")
        conditions: list[AnyCondition] = [RatingCondition(n_classes=2), PreferenceCondition()]
    else:
        values = {key: getattr(experiment, key) for key in FIELD_LABELS if key not in ("conditions", "env_kwargs")}
        values["segment_seconds"] = (
            experiment.segment_seconds if experiment.segment_seconds is not None else DEFAULT_SEGMENT_SECONDS
        )
        values["env_kwargs"] = json.dumps(experiment.env_kwargs or {})
        values["trainer_config"] = json.dumps(experiment.trainer_config or {}, indent=1) if experiment.trainer_config else "{}"
        values["segment_steps"] = "" if experiment.segment_steps is None else experiment.segment_steps
        values["attention_min_pass_rate"] = (
            "" if experiment.attention_min_pass_rate is None else experiment.attention_min_pass_rate
        )
        conditions = list(parse_conditions(experiment.conditions))
    for i in range(MAX_CONDITIONS):
        c = conditions[i] if i < len(conditions) else None
        values[f"condition_{i}_kind"] = c.kind if c is not None else ""
        values[f"condition_{i}_n_classes"] = str(c.n_classes) if isinstance(c, RatingCondition) else ""
        values[f"condition_{i}_class_labels"] = ", ".join(c.class_labels) if isinstance(c, RatingCondition) else ""
    return values


# --- experiments ----------------------------------------------------------------------------


def get_experiment(session: Session, experiment_id: int) -> Experiment:
    experiment = session.get(Experiment, experiment_id)
    if experiment is None:
        raise NotFound("no such experiment")
    return experiment


def _apply(experiment: Experiment, data: ExperimentIn) -> None:
    experiment.name = data.name
    experiment.env_id = data.env_id
    experiment.env_kwargs = dict(data.env_kwargs)
    experiment.instructions = data.instructions
    experiment.consent_text = data.consent_text
    experiment.conditions = dump_conditions(data.conditions)
    experiment.segment_seconds = data.segment_seconds
    experiment.segment_steps = data.segment_steps  # None: clips are set in seconds
    experiment.trainer_config = dict(data.trainer_config)
    experiment.condition_minutes = data.condition_minutes
    experiment.break_minutes = data.break_minutes
    experiment.practice_queries = data.practice_queries
    experiment.total_steps = data.total_steps
    experiment.queue_size = data.queue_size
    experiment.retrain_every = data.retrain_every
    experiment.query_selection = data.query_selection
    experiment.ground_truth_meaningful = data.ground_truth_meaningful
    experiment.flow = data.flow
    experiment.repeat_share = data.repeat_share
    experiment.repeats_train = data.repeats_train
    experiment.attention_share = data.attention_share
    experiment.attention_min_pass_rate = data.attention_min_pass_rate


def create_experiment(session: Session, *, data: ExperimentIn, created_by: ResearcherAccount | None = None) -> Experiment:
    """A new experiment from validated form data (commits), noting who created it."""
    experiment = Experiment(created_by_id=created_by.id if created_by is not None else None)
    _apply(experiment, data)
    session.add(experiment)
    session.commit()
    return experiment


def _count(session: Session, model: type, *where: Any) -> int:
    return session.scalar(select(func.count()).select_from(model).where(*where)) or 0


def all_experiments(session: Session) -> list[Experiment]:
    """Every experiment, archived ones included, oldest first."""
    return list(session.scalars(select(Experiment).order_by(Experiment.id)))


@nothing_on_refusal
def update_experiment(session: Session, *, experiment: Experiment, data: ExperimentIn) -> Experiment:
    """Change an experiment that has not started (commits); Conflict once it has.

    Once participants exist, their runs follow the conditions, so those are fixed; once the
    trainer has taken up one of its runs, so are the training settings.
    """
    refusal = edit_refusal(session, experiment)
    if refusal:
        raise Conflict(refusal)
    if _count(session, Participant, Participant.experiment_id == experiment.id) > 0:
        if dump_conditions(data.conditions) != experiment.conditions:
            raise Conflict(
                "This experiment already has participants, each with a trainer run per condition, so its conditions "
                "can no longer change. Clone it to use other conditions."
            )
    touched = _count(
        session, Run, Run.experiment_id == experiment.id, Run.status != RunStatus.waiting.value
    )
    if touched:
        new = data.model_dump()
        changed = [
            FIELD_LABELS[f] for f in TRAINING_FIELDS
            if (getattr(experiment, f) or ({} if f in ("env_kwargs", "trainer_config") else None)) != new[f]
        ]
        if changed:
            raise Conflict(
                f"The trainer has already taken up runs of this experiment, so these can no longer change: "
                f"{', '.join(changed)}. Clone it to change them."
            )
    _apply(experiment, data)
    for run in session.scalars(
        select(Run).where(Run.experiment_id == experiment.id, Run.status == RunStatus.waiting.value)
    ):
        run.total_steps = experiment.total_steps
    session.commit()
    return experiment


_COPIED = (
    "env_id", "env_kwargs", "instructions", "consent_text", "conditions", "segment_seconds", "segment_steps", "total_steps",
    "queue_size", "retrain_every", "query_selection", "flow", "condition_minutes", "break_minutes",
    "practice_queries", "questionnaire_after_condition", "questionnaire_final", "ground_truth_meaningful",
    "trainer_config", "repeat_share", "repeats_train", "attention_share", "attention_min_pass_rate",
)


def clone_experiment(
    session: Session, *, experiment: Experiment, created_by: ResearcherAccount | None = None
) -> Experiment:
    """A not-started copy of an experiment's configuration and sample videos, without participants
    (commits); the copy is created by ``created_by``."""
    copy = Experiment(
        name=f"Copy of {experiment.name}"[:200], archived=False, started_at=None,
        created_by_id=created_by.id if created_by is not None else None,
    )  # fmt: skip
    for key in _COPIED:
        value = getattr(experiment, key)
        setattr(copy, key, json.loads(json.dumps(value)) if isinstance(value, (dict, list)) else value)
    session.add(copy)
    session.flush()
    for sample in list_samples(session, experiment=experiment):
        session.add(
            SampleVideo(
                experiment_id=copy.id, desired=sample.desired, caption=sample.caption, video=sample.video,
                mime_type=sample.mime_type, segment_id=None,
            )
        )
    from app.raters import anchors  # (it uses this module's upload checks)

    anchors.copy_anchors(session, source=experiment, target=copy)
    attention.copy_checks(session, source=experiment, target=copy)
    session.commit()
    return copy


def set_archived(
    session: Session, *, experiment: Experiment, archived: bool, end_conditions: bool = False,
    now: datetime | None = None,
) -> Experiment:
    """Hide an experiment from the overview (or show it again); its data stays (commits).
    Archiving pauses its runs, unarchiving resumes those it paused (app.runs.service). Archiving
    is refused (Conflict, nothing changed) while participants are in a timed condition, unless
    `end_conditions`: those then end now, flagged `archived` (app.runs.service.archive_conditions)."""
    if archived and not experiment.archived:
        runs.archive_conditions(session, experiment=experiment, end_conditions=end_conditions, now=now)
        runs.pause_for_archive(session, experiment=experiment)
    elif not archived and experiment.archived:
        runs.resume_after_archive(session, experiment=experiment)
    experiment.archived = archived
    session.commit()
    return experiment


def list_archived(session: Session) -> list[Experiment]:
    return list(session.scalars(select(Experiment).where(Experiment.archived.is_(True)).order_by(Experiment.id)))


# --- sample videos --------------------------------------------------------------------------


@nothing_on_refusal
def add_sample(
    session: Session, *, experiment: Experiment, video: bytes, desired: bool, caption: str
) -> SampleVideo:
    """Store an uploaded sample video (commits); Invalid unless it is an MP4 within the size limit."""
    refusal = edit_refusal(session, experiment)
    if refusal:
        raise Conflict(refusal)
    problem = video_problem(video)
    if problem:
        raise Invalid(problem)
    if holds_nul(caption):
        raise Invalid("the caption must not hold a NUL character (\\0), which cannot be stored")
    sample = SampleVideo(
        experiment_id=experiment.id, desired=desired, caption=caption.strip()[:500], video=video,
        mime_type="video/mp4",
    )
    session.add(sample)
    session.commit()
    return sample


@nothing_on_refusal
def add_sample_from_clip(
    session: Session, *, experiment: Experiment, clip_id: int, desired: bool, caption: str
) -> SampleVideo:
    """Use a clip the trainer rendered from a stored segment as a sample video (commits)."""
    clip = session.get(Clip, clip_id)
    if clip is None:
        raise NotFound(f"there is no clip {clip_id}")
    sample = add_sample(session, experiment=experiment, video=clip.video, desired=desired, caption=caption)
    sample.segment_id = clip.segment_id
    session.commit()
    return sample


def list_samples(session: Session, *, experiment: Experiment) -> list[SampleVideo]:
    return list(
        session.scalars(
            select(SampleVideo)
            .options(defer(SampleVideo.video))  # loaded when used (a clone); pages stream each by its URL
            .where(SampleVideo.experiment_id == experiment.id)
            .order_by(SampleVideo.desired.desc(), SampleVideo.id)
        )
    )


def get_sample(session: Session, *, experiment: Experiment, sample_id: int) -> SampleVideo:
    sample = session.get(SampleVideo, sample_id)
    if sample is None or sample.experiment_id != experiment.id:
        raise NotFound("no such sample video")
    return sample


@nothing_on_refusal
def delete_sample(session: Session, *, experiment: Experiment, sample_id: int) -> None:
    refusal = edit_refusal(session, experiment)
    if refusal:
        raise Conflict(refusal)
    session.delete(get_sample(session, experiment=experiment, sample_id=sample_id))
    session.commit()


# --- participants ---------------------------------------------------------------------------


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


@dataclass(frozen=True)
class ConditionProgress:
    name: str  # e.g. "rating-2", "preference"
    run_id: int
    run_status: str
    labels: int  # given for real (app.vocabulary.given)
    skipped: int
    started_at: datetime | None
    ends_at: datetime | None
    finished_at: datetime | None
    state: ConditionState


@dataclass(frozen=True)
class ParticipantRow:
    participant: Participant
    stage: str
    conditions: list[ConditionProgress]  # in this participant's order
    seconds_left: float | None  # of the condition running now, if timed

    @property
    def order(self) -> str:
        return " → ".join(c.name for c in self.conditions)

    @property
    def labels_by_condition(self) -> dict[str, int]:
        return {c.name: c.labels for c in self.conditions}


def _stage_name(experiment: Experiment, participant: Participant, n_conditions: int, names: list[str]) -> str:
    try:
        from app.participants import flow
    except ImportError:  # the flow service is optional here
        return f"stage {participant.stage_index}"
    stages = flow.stages_for(experiment, n_conditions)
    if participant.stage_index >= len(stages):
        return f"stage {participant.stage_index}"
    stage = stages[participant.stage_index]
    kind = str(getattr(stage, "kind", stage))
    position = getattr(stage, "position", None)
    if kind in ("consent", "samples") and participant.stage_started_at is None:
        return "not started"
    if position is not None and position < len(names):
        return f"{kind} {position + 1} ({names[position]})"
    if kind == "questionnaire":
        return "final questionnaire"
    return kind


def participant_rows(session: Session, *, experiment: Experiment, now: datetime) -> list[ParticipantRow]:
    """One row per participant: code, order, stage, labels per condition, time left."""
    participants = list(
        session.scalars(select(Participant).where(Participant.experiment_id == experiment.id).order_by(Participant.id))
    )
    label_counts: dict[tuple[int, int], tuple[int, int]] = {
        (pid, rid): (int(labels), int(skips))
        for pid, rid, labels, skips in session.execute(
            select(Label.participant_id, Label.run_id, count_given(), count_skips())
            .join(Participant, Participant.id == Label.participant_id)
            .where(Participant.experiment_id == experiment.id, *answered())
            .group_by(Label.participant_id, Label.run_id)
        )
    }
    assignments: dict[int, list[tuple[Assignment, Run]]] = {}
    for assignment, run in session.execute(
        select(Assignment, Run)
        .join(Run, Run.id == Assignment.run_id)
        .join(Participant, Participant.id == Assignment.participant_id)
        .where(Participant.experiment_id == experiment.id)
        .order_by(Assignment.participant_id, Assignment.position)
    ):
        assignments.setdefault(assignment.participant_id, []).append((assignment, run))
    rows = []
    for participant in participants:
        progress = []
        seconds_left = None
        for assignment, run in assignments.get(participant.id, []):
            labels, skips = label_counts.get((participant.id, run.id), (0, 0))
            active = active_time(
                started_at=assignment.started_at, ends_at=assignment.ends_at, finished_at=assignment.finished_at,
                now=now, paused_s=assignment.paused_s or 0.0, paused_since=assignment.paused_since,
            )
            progress.append(
                ConditionProgress(
                    name=condition_name(run.feedback_kind, run.n_classes), run_id=run.id, run_status=run.status,
                    labels=labels, skipped=skips, started_at=assignment.started_at,
                    ends_at=assignment.ends_at, finished_at=assignment.finished_at, state=active.state,
                )
            )
            end = current_end(assignment.ends_at, assignment.paused_since, now)
            if active.state is ConditionState.labelling and end is not None:
                seconds_left = (end - now).total_seconds()
        names = [c.name for c in progress]
        stage = _stage_name(experiment, participant, len(progress), names)
        rows.append(ParticipantRow(participant, stage, progress, seconds_left))
    return rows


def format_seconds(seconds: float | None) -> str:
    if seconds is None:
        return "–"
    return str(timedelta(seconds=int(seconds)))[-5:] if seconds < 3600 else str(timedelta(seconds=int(seconds)))
