"""An experiment's clips from an existing Minari dataset instead of a live run: where the dataset
is, whether it is of the experiment's env, and how each episode's MuJoCo states are had.

The web app stores the choice (`Experiment.source_dataset`) once `check_source` has found the
dataset usable; the trainer (trainer.dataset_run) cuts its episodes into segments, has them
rendered and queues them. Both read the dataset through this module, so they agree on what is
usable:

- where: a folder (the dataset's own, or its `data/`), or a dataset id in the local Minari root
  (`MINARI_DATASETS_PATH`, else ~/.minari/datasets). Nothing is ever downloaded.
- the env: the dataset's env spec must name the experiment's env id, made with the same options,
  and its observations and actions must be flat (Box) of the env's shapes.
- the states to render: `qpos` and `qvel` in the episodes' infos, one per observation, if
  stepping each stored state with its action gives the next stored observation; else a replay of
  the actions from the episode's recorded start (`reset(seed=...)` with the seed Minari keeps
  per episode), if that gives the stored observations. Neither: refused, with both reasons.

Minari is the optional extra `rbrl-studio[datasets]`; without it a choice is refused and says so.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.environments import make_env, mujoco_model_data, segment_steps_for
from app.vocabulary import DEFAULT_SEGMENT_SECONDS

INFOS = "infos"  # the states stored in the episodes' infos
REPLAY = "replay"  # the states a replay of the actions from the recorded start goes through
# How close a re-made observation must come to the stored one. MuJoCo is deterministic, but a
# state put into MjData from outside starts the solver without its warm start: not bit for bit.
TOLERANCE = 1e-3
# Options that change how an env is shown, not what it does: not compared.
_DISPLAY_OPTIONS = ("render_mode",)


class DatasetRefused(ValueError):
    """A dataset that cannot give an experiment its clips; the message says why."""


@dataclass(frozen=True)
class Source:
    """A usable dataset, as `check_source` found it."""

    choice: str
    """What the experiment stores: the folder's absolute path, or the id as given."""
    data_path: Path
    dataset_id: str
    episodes: int
    steps: int
    states: str
    """INFOS or REPLAY: where the states to render come from."""
    segment_steps: int
    segments: int
    """Whole segments of `segment_steps` the episodes cut into (each episode's rest is left out)."""


@dataclass(frozen=True)
class SegmentRef:
    """Where one segment lies in the dataset: `steps` steps of episode `episode` from `start`.

    `env_step` counts the dataset's steps, episode after episode, to the segment's end: unique
    per segment, it is the segment's `env_step` in the database, so a resumed run knows which it
    has asked about already."""

    episode: int
    start: int
    steps: int
    env_step: int


def minari_root() -> Path:
    """Where Minari keeps local datasets: MINARI_DATASETS_PATH, else ~/.minari/datasets."""
    value = os.environ.get("MINARI_DATASETS_PATH")
    return Path(value) if value else Path.home() / ".minari" / "datasets"


def _data_folder(path: Path) -> Path | None:
    for folder in (path / "data", path):
        if (folder / "metadata.json").is_file():
            return folder
    return None


def locate(choice: str) -> tuple[str, Path]:
    """The dataset a choice names: what to store for it, and its data folder; DatasetRefused if none."""
    text = choice.strip()
    if not text:
        raise DatasetRefused("name a Minari dataset: its folder, or its id in the local Minari root")
    path = Path(text).expanduser()
    if path.exists():
        folder = _data_folder(path)
        if folder is None:
            raise DatasetRefused(f"{text} is not a Minari dataset: it holds no metadata.json, nor data/metadata.json")
        return str(path.resolve()), folder
    root = minari_root()
    relative = Path(text)
    folder = None if relative.is_absolute() or ".." in relative.parts else _data_folder(root / relative)
    if folder is None:
        raise DatasetRefused(
            f"no Minari dataset {text}: no such folder, and no dataset of that id in the local Minari root {root} "
            "(MINARI_DATASETS_PATH); datasets are not downloaded"
        )
    return text, folder


def _require_minari() -> Any:
    try:
        import h5py  # noqa: F401  (Minari's storage)
        import minari
    except ImportError as exc:
        raise DatasetRefused(
            f"clips from a dataset need Minari ({exc.name} is missing): pip install 'rbrl-studio[datasets]'"
        ) from None
    return minari


def open_dataset(choice: str) -> tuple[str, Any]:
    """What to store for a choice, and its `minari.MinariDataset`; DatasetRefused if it cannot be read."""
    minari = _require_minari()
    stored, folder = locate(choice)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            return stored, minari.MinariDataset(folder)
    except Exception as exc:  # noqa: BLE001 - a broken file or a Minari version this one cannot read
        raise DatasetRefused(f"cannot read the Minari dataset {choice.strip()}: {exc}") from None


def episode_metadata(dataset: Any) -> list[dict[str, Any]]:
    """Each episode's metadata (its `total_steps`, the `seed` and `options` it was reset with)."""
    return list(dataset.storage.get_episode_metadata(range(dataset.storage.total_episodes)))


def segment_refs(lengths: list[int], segment_steps: int) -> list[SegmentRef]:
    """Non-overlapping segments of `segment_steps` from each episode's start; a shorter rest is left out."""
    refs, offset = [], 0
    for episode, length in enumerate(lengths):
        for start in range(0, length - segment_steps + 1, segment_steps):
            refs.append(SegmentRef(episode, start, segment_steps, offset + start + segment_steps))
        offset += length
    return refs


def episodes(dataset: Any, indices: list[int]) -> Iterator[Any]:
    """The episodes (minari.EpisodeData) at these indices, in order."""
    return dataset.iterate_episodes(indices)


# --- the env ---------------------------------------------------------------------------------


def _plain(options: Mapping[str, Any]) -> dict[str, Any]:
    """Options as JSON has them (tuples are lists), less those that only change the picture."""
    return {k: v for k, v in json.loads(json.dumps(dict(options), default=str)).items() if k not in _DISPLAY_OPTIONS}


def _check_env_spec(dataset: Any, name: str, env_id: str, env_kwargs: Mapping[str, Any]) -> None:
    import gymnasium

    from app.environments import register_envs

    spec = dataset.env_spec
    if spec is None:
        raise DatasetRefused(f"{name} names no environment (its env_spec is empty), so it cannot be shown as {env_id}")
    if spec.id != env_id:
        raise DatasetRefused(
            f"{name} was collected in {spec.id}, not in the experiment's {env_id}: choose {spec.id} as the "
            "environment, or another dataset"
        )
    register_envs()
    try:
        registered = gymnasium.spec(env_id).kwargs
    except gymnasium.error.Error:
        return  # an env id gymnasium does not know: the env's own check says so
    ours, theirs = _plain({**registered, **env_kwargs}), _plain(spec.kwargs or {})
    if ours != theirs:
        raise DatasetRefused(
            f"{name} was collected in {env_id} made with the options {json.dumps(theirs)}, and the experiment's "
            f"are {json.dumps(ours)}: set the environment options to the dataset's"
        )


def _check_spaces(dataset: Any, name: str, env_id: str, env: Any) -> None:
    import gymnasium

    for what, theirs, ours in (
        ("observations", dataset.observation_space, env.observation_space),
        ("actions", dataset.action_space, env.action_space),
    ):
        if not isinstance(theirs, gymnasium.spaces.Box) or theirs.shape != ours.shape:
            raise DatasetRefused(f"{name}'s {what} are {theirs}, where {env_id} has {ours}")


# --- the states ------------------------------------------------------------------------------


def _off(made: Any, stored: Any) -> float | None:
    """How far a re-made observation is from the stored one, if further than TOLERANCE allows."""
    made, stored = np.asarray(made, dtype=np.float64), np.asarray(stored, dtype=np.float64)
    if made.shape != stored.shape:
        return float("inf")
    if np.allclose(made, stored, rtol=TOLERANCE, atol=TOLERANCE):
        return None
    return float(np.max(np.abs(made - stored)))


def _set_state(env: Any, qpos: np.ndarray, qvel: np.ndarray) -> None:
    import mujoco

    model, data = mujoco_model_data(env)
    data.qpos[:], data.qvel[:] = qpos, qvel
    mujoco.mj_forward(model, data)


def infos_problem(env: Any, episode: Any) -> str | None:
    """Why the episode's infos do not give its states (None: they do): no `qpos`/`qvel`, not one
    per observation of the env's sizes, or stepping a stored state with its action does not give
    the next stored observation (the states are of other steps)."""
    infos = episode.infos or {}
    if "qpos" not in infos or "qvel" not in infos:
        return "its episodes' infos hold no qpos and qvel"
    model, _ = mujoco_model_data(env)
    qpos, qvel = np.asarray(infos["qpos"]), np.asarray(infos["qvel"])
    steps = len(episode)
    if qpos.shape != (steps + 1, model.nq) or qvel.shape != (steps + 1, model.nv):
        return (
            f"its infos' qpos {qpos.shape} and qvel {qvel.shape} are not one state per observation "
            f"({steps + 1} × {model.nq} and {steps + 1} × {model.nv})"
        )
    env.reset(seed=0)
    for t in range(steps):
        _set_state(env, qpos[t], qvel[t])
        off = _off(env.step(episode.actions[t])[0], episode.observations[t + 1])
        if off is not None:
            return (
                f"stepping episode {episode.id}'s stored state {t} with its action does not give the next stored "
                f"observation (off by {off:.3g}): its infos' qpos and qvel are not the states of its observations"
            )
    return None


def _reset_options(options: Any) -> dict[str, Any] | None:
    """The options an episode was reset with, less Minari's own."""
    if not isinstance(options, dict):
        return None
    rest = {k: v for k, v in options.items() if k != "minari_autoseed"}
    return rest or None


def replay_states(env: Any, episode: Any, metadata: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The state each action of the episode was taken in, by a replay of its actions from its
    recorded start; DatasetRefused where the episode has none, or the replay leaves its stored
    observations."""
    seed = metadata.get("seed")
    if seed is None:
        raise DatasetRefused("its episodes record no seed to replay them from (reset(seed=...))")
    obs, _ = env.reset(seed=int(seed), options=_reset_options(metadata.get("options")))
    model, data = mujoco_model_data(env)
    steps = len(episode)
    qpos, qvel = np.empty((steps, model.nq)), np.empty((steps, model.nv))
    for t in range(steps + 1):
        off = _off(obs, episode.observations[t])
        if off is not None:
            raise DatasetRefused(
                f"replaying episode {episode.id}'s actions from reset(seed={int(seed)}) does not give its stored "
                f"observations (observation {t} off by {off:.3g})"
            )
        if t == steps:
            break
        qpos[t], qvel[t] = data.qpos, data.qvel
        obs = env.step(episode.actions[t])[0]
    return qpos, qvel


def episode_states(env: Any, episode: Any, metadata: Mapping[str, Any], states: str) -> tuple[np.ndarray, np.ndarray]:
    """qpos (T, nq) and qvel (T, nv): the state each of the episode's T actions was taken in."""
    if states == INFOS:
        steps = len(episode)
        return np.asarray(episode.infos["qpos"])[:steps], np.asarray(episode.infos["qvel"])[:steps]
    return replay_states(env, episode, metadata)


# --- the check -------------------------------------------------------------------------------


def check_source(
    choice: str, *, env_id: str, env_kwargs: Mapping[str, Any], segment_seconds: float | None = None,
    segment_steps: int | None = None,
) -> Source:  # fmt: skip
    """The dataset a choice names, if it can give the experiment its clips; else DatasetRefused
    saying why: none found, unreadable, of another env, no episode as long as a clip, or
    neither its infos' states nor a replay give its observations (checked on its first episode;
    the trainer checks each episode it replays)."""
    stored, dataset = open_dataset(choice)
    name = choice.strip()
    _check_env_spec(dataset, name, env_id, env_kwargs)
    try:
        env = make_env(env_id, dict(env_kwargs))
    except Exception as exc:  # noqa: BLE001 - options the env refuses: said by the env's own check too
        raise DatasetRefused(f"{env_id} cannot be made with these options to check {name} ({exc})") from None
    try:
        _check_spaces(dataset, name, env_id, env)
        metadata = episode_metadata(dataset)
        lengths = [int(m["total_steps"]) for m in metadata]
        if not lengths:
            raise DatasetRefused(f"{name} has no episodes")
        dt = float(env.unwrapped.dt)
        steps = segment_steps or segment_steps_for(segment_seconds or DEFAULT_SEGMENT_SECONDS, dt)
        segments = len(segment_refs(lengths, steps))
        if segments == 0:
            raise DatasetRefused(
                f"{name}'s episodes are at most {max(lengths)} steps long, shorter than a clip of {steps} steps "
                f"({steps * dt:g} s): choose shorter clips"
            )
        first = next(iter(episodes(dataset, [0])))
        states = INFOS
        from_infos = infos_problem(env, first)
        if from_infos is not None:
            states = REPLAY
            try:
                replay_states(env, first, metadata[0])
            except DatasetRefused as exc:
                raise DatasetRefused(
                    f"{name} cannot be rendered: {from_infos}, and {exc}; a dataset needs one of the two"
                ) from None
    finally:
        env.close()
    return Source(
        choice=stored, data_path=Path(dataset.storage.data_path), dataset_id=dataset.id, episodes=len(lengths),
        steps=sum(lengths), states=states, segment_steps=steps, segments=segments,
    )  # fmt: skip


def checked_choice(choice: str, fields: Mapping[str, Any]) -> str:
    """The experiment form's check of its dataset field (`fields`: the form's other fields, as
    validated so far): what to store, or DatasetRefused. Without a valid env id there is nothing
    to check against, and the env id's own error says so: the choice is kept as it is."""
    env_id = fields.get("env_id")
    if env_id is None:
        return choice.strip()
    return check_source(
        choice, env_id=env_id, env_kwargs=fields.get("env_kwargs") or {},
        segment_seconds=fields.get("segment_seconds"), segment_steps=fields.get("segment_steps"),
    ).choice  # fmt: skip
