"""An experiment's `trainer_config`: per-experiment trainer settings, checked when the experiment
is made so that a bad one is refused then, not when a worker claims its first run.

The checks are the trainer's own: the settings must build a `run_settings.run.RunConfig` through
`run_config_from_experiment` (unknown keys, a PPO preset, the dataclasses' own checks), and each
value must have the type its dataclass field declares. Nothing here lists the fields, so a field
the trainer gains is settable at once. The sections (`ppo`, `reward`, `render`) are the
RunConfig fields that are dataclasses; other keys set RunConfig's own fields, except those the
experiment or its runs set themselves (below).
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from pydantic import TypeAdapter, ValidationError

from run_settings.run import RunConfig, run_config_from_experiment

# RunConfig fields an experiment's own settings or each run decide; trainer_config may not.
SET_ELSEWHERE = (
    "env_id", "env_kwargs", "feedback_kind", "n_classes", "segment_steps", "total_steps", "queue_size",
    "retrain_every", "query_selection", "checkpoint_dir",
)  # fmt: skip
# RunConfig fields of benchmark runs alone (research/synthetic.py): a study's runs learn from its people.
BENCHMARK_ONLY = ("reward_source",)


# Levels of JSON objects and lists: trainer_config, a section, a list setting (net_arch), one spare.
MAX_NESTING = 4


class TrainerConfigError(ValueError):
    """A setting the trainer would refuse; `key` names it, e.g. `ppo.learning_rate`."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}" if key else message)
        self.key = key


def _fields(cls: type) -> dict[str, Any]:
    """A dataclass's field names and their types (annotations resolved)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _too_deep(value: Any, levels: int) -> list[str] | None:
    """The keys down to where `value` holds objects or lists more than `levels` deep, or None."""
    if not isinstance(value, (dict, list)):
        return None
    if levels == 0:
        return []
    items = value.items() if isinstance(value, dict) else ((None, inner) for inner in value)
    for name, inner in items:
        found = _too_deep(inner, levels - 1)
        if found is not None:
            return found if name is None else [str(name), *found]
    return None


def check_nesting(trainer_config: Any) -> None:
    """TrainerConfigError naming the setting whose value nests deeper than any setting does."""
    keys = _too_deep(trainer_config, MAX_NESTING)
    if keys is not None:
        key = ".".join(keys[:2])  # the section and setting, not keys within its value
        raise TrainerConfigError(key, "nested too deep; a setting is a number, true/false, text or a list of numbers")


def _check_value(key: str, hint: Any, value: Any) -> None:
    if hint is Path or hint == Path | None:
        hint = str | None if hint != Path else str  # a path is written as text in JSON
    if typing.get_origin(hint) is tuple and typing.get_args(hint)[1:] == (Ellipsis,):
        hint = list[typing.get_args(hint)[0]]  # a tuple is written as a list in JSON
    try:
        # Strict: true is not 1 and "3" is not 3; a float field takes a whole number.
        TypeAdapter(float | int if hint is float else hint).validate_python(value, strict=True)
    except ValidationError as exc:
        name = getattr(hint, "__name__", str(hint))
        raise TrainerConfigError(key, f"must be {name}, not {value!r} ({exc.errors()[0]['msg']})") from None


def check_trainer_config(trainer_config: Any, *, env_id: str) -> dict[str, Any]:
    """`trainer_config` if the trainer accepts it for this env, else TrainerConfigError naming
    the first bad key. `{}` (no settings) needs no check."""
    if not isinstance(trainer_config, dict):
        raise TrainerConfigError("", 'must be a JSON object, e.g. {"ppo": {"learning_rate": 0.0001}}')
    if not trainer_config:
        return {}
    check_nesting(trainer_config)
    top = _fields(RunConfig)
    sections = {name: hint for name, hint in top.items() if dataclasses.is_dataclass(hint)}
    for key, value in trainer_config.items():
        if key in SET_ELSEWHERE:
            raise TrainerConfigError(key, "is set by the experiment's own fields, not in trainer_config")
        if key in BENCHMARK_ONLY:
            raise TrainerConfigError(key, "is for benchmark runs: a study's runs learn from its people's labels")
        if key in sections:
            if not isinstance(value, dict):
                raise TrainerConfigError(key, "must be a JSON object of settings")
            fields = _fields(sections[key])
            for name, inner in value.items():
                if name in fields:
                    _check_value(f"{key}.{name}", fields[name], inner)
        elif key in top:
            _check_value(key, top[key], value)
        else:
            known = sorted(k for k in top if k not in SET_ELSEWHERE + BENCHMARK_ONLY)
            raise TrainerConfigError(key, f"is not a trainer setting; settings: {', '.join(known)}")
    # The trainer's own assembly: unknown keys within a section, presets, the dataclasses' checks.
    problem = _assembly_problem(trainer_config, env_id)
    if problem is None:
        return trainer_config
    # Name the key: the first setting the trainer refuses on its own, else the section whose
    # settings clash together (e.g. n_envs not dividing n_steps).
    for key, value in trainer_config.items():
        for name, inner in (value.items() if key in sections else [(None, value)]):
            single = {key: {name: inner}} if name is not None else {key: value}
            alone = _assembly_problem(single, env_id)
            if alone is not None:
                raise TrainerConfigError(key if name is None else f"{key}.{name}", alone)
    raise TrainerConfigError(next((k for k in trainer_config if k in sections), ""), problem)


def _assembly_problem(trainer_config: dict[str, Any], env_id: str) -> str | None:
    """Why `run_config_from_experiment` refuses these settings for a stand-in experiment, or None."""
    experiment = SimpleNamespace(
        trainer_config=trainer_config, env_id=env_id, env_kwargs={}, query_selection="disagreement",
        queue_size=10, retrain_every=10,
    )
    run = SimpleNamespace(id=0, feedback_kind="rating", n_classes=2, total_steps=1, seed=0)
    try:
        run_config_from_experiment(experiment, run, segment_steps=1, data_dir=Path("."))
    except (ValueError, TypeError) as exc:
        return str(exc)
    return None
