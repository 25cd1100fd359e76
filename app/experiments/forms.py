"""The experiment form: its fields and their checks (`ExperimentIn`, the same for the web form and
the CLI's experiment file), parsing what a browser sends, and the values the form starts with."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator

from app.conditions import MAX_CLASSES, AnyCondition, Condition, PreferenceCondition, RatingCondition, parse_conditions
from app.experiments.env_options import check_env_id, env_kwargs_problem
from app.experiments.trainer_settings import TrainerConfigError, check_nesting, check_trainer_config
from app.models import Experiment
from app.raters.attention import MAX_ATTENTION_SHARE
from app.raters.repeats import MAX_REPEAT_SHARE
from app.schemas import holds_nul
from app.vocabulary import DEFAULT_SEGMENT_SECONDS, PREFERENCE, RATING

MAX_CONDITIONS = 4  # condition slots on the form; 4! = 24 orders to balance


class FormErrors(Exception):
    """Form input that does not validate: field name -> message. Nothing was stored."""

    def __init__(self, errors: dict[str, str]) -> None:
        super().__init__("; ".join(f"{k}: {v}" for k, v in errors.items()))
        self.errors = errors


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
    # Clips from a Minari dataset instead of a live run (app.experiments.dataset_source); last, so
    # that its check sees the env and the clip length.
    source_dataset: str | None = Field(default=None, max_length=1000)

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

    @field_validator("segment_steps", "attention_min_pass_rate", "source_dataset", mode="before")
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

    @field_validator("source_dataset")
    @classmethod
    def _dataset_usable(cls, value: str | None, info: ValidationInfo) -> str | None:
        from app.experiments import dataset_source  # deferred: only an experiment that names a dataset needs it

        return None if value is None else dataset_source.checked_choice(value, info.data)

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
    "source_dataset": "Clips from a dataset",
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


_FORM_ORDER = ["name", "env_id", "env_kwargs", "source_dataset", "instructions", "consent_text", "ground_truth_meaningful", "conditions"] + [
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
        values["source_dataset"] = experiment.source_dataset or ""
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
