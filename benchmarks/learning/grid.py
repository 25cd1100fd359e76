"""The learning benchmark's grid: its sizes, the runs it makes and where each keeps its folder."""

from __future__ import annotations

import trainer  # noqa: F401  (sets MUJOCO_GL before anything loads mujoco)

import concurrent.futures as futures
import dataclasses
import json
import multiprocessing
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any


DEFAULT_ENVS = ("HalfCheetah-v5", "Hopper-v5")
DEFAULT_CLASSES = (2, 3, 4, 5, 6)
# The paper's Walker (DeepMind Control) never ends an episode early. Walker2d-v5 by default ends
# one when the walker falls; with a learned reward that leaks the task through the episode length
# and, since segments never cross an episode's end, the reward model would never see a fall.
# `--terminate` keeps the envs' own termination.
NO_TERMINATION = {"Walker2d-v5": {"terminate_when_unhealthy": False}, "Hopper-v5": {"terminate_when_unhealthy": False}}
# BPref's PrefPPO scripts for DeepMind Control, which the paper's runs use: 32,000 steps of
# exploration on a state-entropy reward (trainer.rl.exploration) before the first queries.
UNSUPERVISED_STEPS = {"dm_control/walker-walk-v0": 32_000, "dm_control/quadruped-walk-v0": 32_000}


@dataclass(frozen=True)
class Size:
    """How big a benchmark is; every condition gets the same."""

    envs: tuple[str, ...]
    classes: tuple[int, ...]
    preference: bool
    ceiling: bool
    seeds: int
    steps: int
    label_budget: int
    labels_per_round: int
    first_feedback: int
    feedback_every: int
    final_episodes: int
    """Final return = episode-weighted mean over the last rollouts in which episodes ended, enough
    of them to hold this many episodes (`final_return`)."""


# The RbRL authors' schedule (their Walker scripts: 1,000 labels, 100 every 20,000 steps) on
# 1 M steps, the size at which published PPO figures are given (docs/benchmarks.md, "Learning").
DEFAULT_SIZE = Size(
    envs=DEFAULT_ENVS, classes=DEFAULT_CLASSES, preference=True, ceiling=True, seeds=3, steps=1_000_000,
    label_budget=1000, labels_per_round=100, first_feedback=4096, feedback_every=20_000, final_episodes=10,
)
QUICK_SIZE = Size(
    envs=("HalfCheetah-v5",), classes=(4,), preference=True, ceiling=True, seeds=1, steps=3072,
    label_budget=12, labels_per_round=6, first_feedback=512, feedback_every=1024, final_episodes=1,
)
# Small networks and one epoch: the quick size checks the wiring, not the learning. Two envs, so
# that in its 3,072 steps each env ends a 1,000-step episode (8 would end none) and still more
# than one env's segments are recorded and queried.
QUICK_PPO = {"preset": "sb3", "n_steps": 512, "batch_size": 256, "n_epochs": 1, "n_envs": 2}
QUICK_REWARD = {"hidden_size": 32, "n_hidden_layers": 2, "epochs": 5}
# The oracle teachers read true returns, not pixels: the loop still renders and queues every
# query's clip, at a size that costs 0.03 s a clip instead of the default's 0.34 (HalfCheetah,
# 50 steps, llvmpipe on a loaded 2-core machine, 2026-12-19), time that went to the learner.
ORACLE_RENDER = {"width": 64, "height": 64, "max_fps": 5.0}


def condition_label(condition: str) -> str:
    if condition.startswith("rating-"):
        rest = condition[len("rating-"):]
        n, _, option = rest.partition("+")
        return f"RbRL n={n}" + (f" ({option})" if option else "")
    return {"preference": "PbRL", "true-reward": "PPO, true reward"}.get(condition, condition)


def build_configs(
    size: Size, *, terminate: bool, seed0: int = 0, reward_options: Sequence[str] = (), quick: bool = False,
    via: str = "store", run_options: Sequence[str] = (), scale_windows: Sequence[int] = (),
    query_selections: Sequence[str] = (),
) -> list[Any]:
    """Every run of the benchmark, seed-major (all conditions of seed 0 first), the ceiling first."""
    from research.synthetic import SyntheticConfig
    from research.teachers import RatingNoise

    reward = dict(QUICK_REWARD) if quick else {}
    ppo = dict(QUICK_PPO) if quick else {}
    overrides = [("reward", *_parse_override(option)) for option in reward_options]
    overrides += [("run", *_parse_override(option, section="run")) for option in run_options]
    configs = []
    for seed in range(seed0, seed0 + size.seeds):
        for env_id in size.envs:
            kwargs = {} if terminate else dict(NO_TERMINATION.get(env_id, {}))
            common = dict(
                env_id=env_id, env_kwargs=kwargs, total_steps=size.steps, label_budget=size.label_budget,
                labels_per_round=size.labels_per_round, first_feedback_steps=size.first_feedback,
                feedback_every=size.feedback_every, seed=seed, reward=reward, ppo=ppo, via=via,
                render=ORACLE_RENDER,
            )
            if size.ceiling:
                configs.append(SyntheticConfig(feedback="true-reward", **common))
            explore = 0 if quick else UNSUPERVISED_STEPS.get(env_id, 0)
            learned = common if not explore else dict(
                common, run={"unsupervised_steps": explore}, first_feedback_steps=max(size.first_feedback, explore)
            )
            if size.preference:
                configs.append(SyntheticConfig(feedback="preference", **learned))
            for n in size.classes:
                configs.append(SyntheticConfig(feedback="rating", n_classes=n, **learned))
            for section, key, value in overrides:
                changed = {**learned, section: {**learned.get(section, {}), key: value}}
                for n in size.classes:
                    configs.append(SyntheticConfig(feedback="rating", n_classes=n, **changed))
            for selection in query_selections:
                for n in size.classes:
                    configs.append(SyntheticConfig(feedback="rating", n_classes=n, query_selection=selection, **learned))
            for window in scale_windows:
                for n in size.classes:
                    noise = RatingNoise(scale_window=window)
                    configs.append(SyntheticConfig(feedback="rating", n_classes=n, rating_noise=noise, **learned))
    return configs


# What --run-option may change: the worker's own settings a synthetic run leaves free.
RUN_OPTIONS = ("pool_size",)


def _parse_override(option: str, *, section: str = "reward") -> tuple[str, Any]:
    from run_settings.sections import RewardModelConfig

    key, sep, raw = option.partition("=")
    names = {f.name for f in dataclasses.fields(RewardModelConfig)} if section == "reward" else set(RUN_OPTIONS)
    if not sep or key not in names:
        raise SystemExit(f"--{section}-option needs FIELD=VALUE with FIELD one of {sorted(names)}, got {option!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key, value


def condition_of(config: Any) -> str:
    """The config's condition, with any reward-model or run option the benchmark set on it."""
    name = config.condition
    options = {k: v for k, v in config.reward.items() if k not in QUICK_REWARD}
    options |= {k: v for k, v in config.run.items() if k in RUN_OPTIONS}
    if config.rating_noise.scale_window is not None:
        options["scale_window"] = config.rating_noise.scale_window
    if config.query_selection != "disagreement":
        options["query_selection"] = config.query_selection
    if config.feedback == "rating" and options:
        name += "+" + ",".join(f"{k}={v}" for k, v in options.items())
    return name


def run_dir(work: Path, config: Any) -> Path:
    """Where one run keeps its database, checkpoints and rows, so that it can resume."""
    return work / config.env_id / condition_of(config) / f"seed-{config.seed}"


# ---------------------------------------------------------------------------------------------
# Running


def run_one(config: Any, work: Path) -> dict[str, Any]:
    """One run (in a worker process), resumed from its folder under `work`: rows and rounds as dicts."""
    import torch

    from research.synthetic import run_synthetic

    torch.set_num_threads(1)
    return _as_dicts(config, run_synthetic(config, run_dir(work, config)))


def read_partial(configs: Sequence[Any], work: Path) -> list[dict[str, Any]]:
    """The runs as far as their folders under `work` hold them, without training (`--partial`):
    runs stopped part-way, or still going; those with no rows yet are left out."""
    from research.synthetic import read_run

    results = (read_run(config, run_dir(work, config)) for config in configs)
    return [_as_dicts(r.config, r) for r in results if r is not None and r.rows]


def _as_dicts(config: Any, result: Any) -> dict[str, Any]:
    key = {"env": config.env_id, "condition": condition_of(config), "seed": config.seed}
    rows = [{**key, **dataclasses.asdict(row)} for row in result.rows]
    rounds = [
        {**key, **dataclasses.asdict(r), "class_counts": " ".join(str(c) for c in r.class_counts)}
        for r in result.rounds
    ]
    return {**key, "rows": rows, "rounds": rounds, "wall_s": result.wall_s}


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)


def run_all(
    configs: Sequence[Any], *, jobs: int, work: Path,
    on_done: Callable[[dict[str, Any], int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """All runs on `jobs` processes (in this process when jobs == 1), in config order."""
    results: list[dict[str, Any] | None] = [None] * len(configs)
    if jobs <= 1:
        for i, config in enumerate(configs):
            results[i] = run_one(config, work)
            if on_done:
                on_done(results[i], sum(r is not None for r in results), len(configs))
    else:
        # Children inherit these before they import numpy or torch: one thread each.
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
        context = multiprocessing.get_context("spawn")
        with futures.ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=_worker_init) as pool:
            pending = {pool.submit(run_one, config, work): i for i, config in enumerate(configs)}
            for future in futures.as_completed(pending):
                i = pending[future]
                results[i] = future.result()
                if on_done:
                    on_done(results[i], sum(r is not None for r in results), len(configs))
    return [r for r in results if r is not None]
