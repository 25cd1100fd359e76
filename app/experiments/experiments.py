"""Experiments, runs, participants and their assignments; the demo set-up."""

from __future__ import annotations

import inspect
import json
import math
import secrets
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.conditions import PreferenceCondition, RatingCondition, dump_conditions
from app.models import Assignment, Experiment, Participant, Run, RunStatus, utcnow
from app.vocabulary import DEFAULT_SEGMENT_SECONDS

DEMO_NAME = "Demo: HalfCheetah, 4 rating classes"
# Short codes avoid characters people confuse when reading them out (0/O, 1/I/L).
_CODE_ALPHABET = "ABCDEFGHJKMNPQRSTUVWXYZ23456789"


def new_token() -> str:
    """An unguessable participant token: 32 random bytes (256 bits), URL-safe."""
    return secrets.token_urlsafe(32)


def new_code() -> str:
    return "".join(secrets.choice(_CODE_ALPHABET) for _ in range(8))


def create_run(
    session: Session, *, experiment: Experiment, condition: RatingCondition | PreferenceCondition, seed: int = 0
) -> Run:
    run = Run(
        experiment_id=experiment.id,
        feedback_kind=condition.kind,
        class_labels=list(condition.class_labels) if isinstance(condition, RatingCondition) else [],
        status=RunStatus.queued.value,
        total_steps=experiment.total_steps,
        seed=seed,
    )
    session.add(run)
    session.flush()
    return run


def create_participant(session: Session, *, experiment: Experiment) -> Participant:
    participant = Participant(token=new_token(), code=new_code(), experiment_id=experiment.id)
    session.add(participant)
    session.flush()
    return participant


def assign(
    session: Session,
    *,
    participant: Participant,
    run: Run,
    position: int,
    started_at: datetime | None = None,
    ends_at: datetime | None = None,
) -> Assignment:
    assignment = Assignment(
        participant_id=participant.id, run_id=run.id, position=position, started_at=started_at, ends_at=ends_at
    )
    session.add(assignment)
    session.flush()
    return assignment


@dataclass(frozen=True)
class Demo:
    experiment: Experiment
    run: Run
    participant: Participant


def ensure_demo(session: Session) -> Demo:
    """The demo experiment (HalfCheetah-v5, rating, 4 classes), one run, one untimed participant.

    Created on first start; later starts return the same rows, so the printed link stays valid.
    """
    experiment = session.scalar(select(Experiment).where(Experiment.name == DEMO_NAME))
    if experiment is None:
        experiment = Experiment(
            name=DEMO_NAME,
            env_id="HalfCheetah-v5",
            env_kwargs={},
            instructions="Rate how well the cheetah runs forward: fast and upright is very good.",
            flow="open",
            conditions=dump_conditions([RatingCondition(n_classes=4)]),
            segment_seconds=DEFAULT_SEGMENT_SECONDS,
            total_steps=4_000_000,
            ground_truth_meaningful=True,
        )
        session.add(experiment)
        session.flush()
    run = session.scalar(select(Run).where(Run.experiment_id == experiment.id).order_by(Run.id).limit(1))
    if run is None:
        run = create_run(session, experiment=experiment, condition=RatingCondition(n_classes=4))
    participant = session.scalar(
        select(Participant).where(Participant.experiment_id == experiment.id).order_by(Participant.id).limit(1)
    )
    if participant is None:
        participant = create_participant(session, experiment=experiment)
        assign(session, participant=participant, run=run, position=0, started_at=utcnow())
    session.commit()
    return Demo(experiment=experiment, run=run, participant=participant)


# --- environment options (env_kwargs) -------------------------------------------------------

# Bounds on what an option may hold, far beyond any sensible setting of a MuJoCo task, so that
# what is stored is what the trainer can build an env from.
MAX_ENV_NUMBER = 1e6
MAX_ENV_TEXT = 200
MAX_ENV_ITEMS = 16
# The settings of a MuJoCo camera (mujoco.MjvCamera), the keys `default_camera_config` may set:
# the renderer sets each on its camera, so another key would fail every clip.
CAMERA_KEYS = ("type", "fixedcamid", "trackbodyid", "lookat", "distance", "azimuth", "elevation", "orthographic")
_FILE_SUFFIXES = (".xml", ".mjb", ".urdf", ".stl", ".obj", ".png")
# Physics steps per env step: 0 or less breaks the env, and a thousand is already minutes a clip.
MAX_FRAME_SKIP = 1000


@dataclass(frozen=True)
class EnvOption:
    """One keyword argument an env's constructor takes: its type (annotation, else from the
    default) and its default."""

    name: str
    hint: Any
    default: Any


def env_signature(spec: Any) -> dict[str, EnvOption] | None:
    """The options an env's constructor takes, by name; None if it takes any (or cannot be read)."""
    from gymnasium.envs.registration import load_env_creator  # deferred: only the experiment form needs it

    try:
        creator = load_env_creator(spec.entry_point) if isinstance(spec.entry_point, str) else spec.entry_point
        parameters = list(inspect.signature(creator).parameters.values())
    except Exception:  # noqa: BLE001 - an env we cannot inspect is checked by the trainer instead
        return None
    if any(p.kind is inspect.Parameter.VAR_KEYWORD and p.name != "kwargs" for p in parameters):
        return None
    try:
        hints = typing.get_type_hints(creator.__init__ if inspect.isclass(creator) else creator)
    except Exception:  # noqa: BLE001 - unreadable annotations: the defaults say the types
        hints = {}
    options = {}
    for p in parameters:
        if p.kind not in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) or p.name in ("self", "render_mode"):
            continue
        default = None if p.default is inspect.Parameter.empty else p.default
        options[p.name] = EnvOption(p.name, hints.get(p.name, _hint_from_default(default)), default)
    return options


def _hint_from_default(default: Any) -> Any:
    """The type an unannotated option takes, read from its default (None: unknown)."""
    if isinstance(default, (bool, int, float, str)):
        return type(default)
    if isinstance(default, tuple) and default and all(isinstance(v, (int, float)) for v in default):
        return tuple[tuple(float for _ in default)]  # type: ignore[misc]
    return None


def _short(value: Any) -> str:
    try:
        text = json.dumps(value)
    except (TypeError, ValueError, RecursionError):
        text = repr(type(value).__name__)
    return text if len(text) <= 40 else text[:37] + "..."


def _number_problem(value: Any, *, whole: bool) -> str | None:
    what = "a whole number" if whole else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (whole and not isinstance(value, int)):
        return f"must be {what}, not {_short(value)}"
    if not math.isfinite(value) or abs(value) > MAX_ENV_NUMBER:
        return f"must be {what} from {-MAX_ENV_NUMBER:,.0f} to {MAX_ENV_NUMBER:,.0f}, not {_short(value)}"
    return None


def _value_problem(option: EnvOption, value: Any, hint: Any) -> str | None:
    """What is wrong with `value` for an option of type `hint`, or None."""
    import numpy as np  # deferred with gymnasium: only the experiment form needs either

    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        problems = [_value_problem(option, value, arg) for arg in args if arg is not type(None)]
        if any(p is None for p in problems):
            return None
        # A value of the right shape for one member (a list for a list) gets that member's reason.
        deeper = [p for p in problems if p and not p.startswith("must be ")]
        if deeper:
            return deeper[0]
        kinds = [p.removeprefix("must be ").rsplit(", not ", 1)[0] for p in problems if p]
        return f"must be {' or '.join(kinds)}, not {_short(value)}"
    if hint is bool:
        return None if isinstance(value, bool) else f"must be true or false, not {_short(value)}"
    if hint is int:
        return _number_problem(value, whole=True)
    if hint is float:
        return _number_problem(value, whole=False)
    if hint is str:
        if not isinstance(value, str):
            return f"must be text, not {_short(value)}"
        if len(value) > MAX_ENV_TEXT or "\x00" in value:
            return f"must be text of at most {MAX_ENV_TEXT} characters, without NUL"
        if _is_file_option(option) and value != option.default:
            # A path would let the trainer open any file on its host; the env's own model is the only one.
            return f'names a file, and may only be the env\'s own {_short(option.default)}, not {_short(value)}'
        return None
    if origin is tuple:
        fixed = [a for a in args if a is not Ellipsis]
        if not isinstance(value, (list, tuple)) or (Ellipsis not in args and len(value) != len(fixed)):
            size = "numbers" if Ellipsis in args else f"{len(fixed)} values"
            return f"must be a list of {size}, not {_short(value)}"
        if len(value) > MAX_ENV_ITEMS:
            return f"must be a list of at most {MAX_ENV_ITEMS} values"
        for i, item in enumerate(value):
            problem = _value_problem(option, item, fixed[min(i, len(fixed) - 1)])
            if problem:
                return f"item {i + 1} {problem}"
        return None
    if hint is np.ndarray:
        if not isinstance(value, (list, tuple)) or not 1 <= len(value) <= MAX_ENV_ITEMS:
            return f"must be a list of 1 to {MAX_ENV_ITEMS} numbers, not {_short(value)}"
        problems = [_number_problem(v, whole=False) for v in value]
        return next((f"item {i + 1} {p}" for i, p in enumerate(problems) if p), None)
    if origin is dict and args and args[0] is str:
        if not isinstance(value, dict):
            return f"must be an object, not {_short(value)}"
        allowed = CAMERA_KEYS if option.name == "default_camera_config" else None
        if len(value) > MAX_ENV_ITEMS:
            return f"must have at most {MAX_ENV_ITEMS} keys"
        for key, item in value.items():
            if allowed is not None and key not in allowed:
                return f"has no key {_short(key)}; its keys are: {', '.join(allowed)}"
            if len(key) > MAX_ENV_TEXT or "\x00" in key:
                return "has a key that is too long or holds NUL"
            problem = _value_problem(option, item, args[1])
            if problem:
                return f"key {_short(key)} {problem}"
        return None
    return "cannot be set here: RbRL studio does not know how to check its type"


def _is_file_option(option: EnvOption) -> bool:
    name = option.name.lower()
    default = option.default if isinstance(option.default, str) else ""
    return name.endswith(("_file", "_path", "_dir", "file", "path")) or default.lower().endswith(_FILE_SUFFIXES)


def env_kwargs_problem(env_id: str, spec: Any, env_kwargs: Mapping[str, Any]) -> str | None:
    """What is wrong with `env_kwargs` for this env, naming the option, or None.

    Each option must be one the env's constructor takes, and its value of the option's type
    (from its annotation, else its default), finite and of a sane size; a file name only the
    env's own model file.
    """
    options = env_signature(spec)
    if options is None:
        return f"the options of {env_id} cannot be read, so none can be set here" if env_kwargs else None
    unknown = sorted(set(env_kwargs) - set(options))
    if unknown:
        return f"{env_id} has no option {', '.join(unknown)}; its options are: {', '.join(options)}"
    for key, value in env_kwargs.items():
        option = options[key]
        problem = _value_problem(option, value, option.hint) if option.hint is not None else (
            "cannot be set here: RbRL studio does not know how to check its type"
        )
        if problem is None:
            problem = _range_problem(key, value)
        if problem:
            return f"{env_id} option {key} {problem}"
    return None


def _range_problem(name: str, value: Any) -> str | None:
    """The bounds a number's type leaves open: frame_skip, and noise and scales that are never negative."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    if name == "frame_skip" and not 1 <= value <= MAX_FRAME_SKIP:
        return f"must be from 1 to {MAX_FRAME_SKIP}, not {_short(value)}"
    if ("noise" in name or name.endswith("scale")) and value < 0:
        return f"must be 0 or more, not {_short(value)}"
    return None


def edit_refusal(session: Session, experiment: Experiment) -> str | None:
    """Why this experiment can no longer be edited at all, or None."""
    if experiment.started_at is not None:
        return (
            f"This experiment started on {experiment.started_at:%Y-%m-%d %H:%M} UTC, when its first participant "
            "began, and can no longer be edited: every participant must see the same study. Clone it to make a "
            "changed copy."
        )
    return None
