"""The learning benchmark: RbRL vs PbRL with synthetic teachers, against PPO on the true reward.

    python -m benchmarks.learning [--quick] [--envs ...] [--seeds 3] [--steps N] [--jobs 2]

The paper's synthetic experiment (White et al. 2024, §5) sized for a 2-core machine: for each
env, RbRL with n ∈ {2, 3, 4, 5, 6} rating classes and PbRL, all with the same label budget and
feedback schedule (a preference label is one pair) and the same PPO steps and hyperparameters,
plus PPO on the env's own reward as the ceiling; several seeds each. Runs go to `--jobs`
processes with one torch thread each (research.synthetic.run_synthetic does one run).

Writes, under `--out` (default docs/):
  learning-runs.csv    ground-truth episode return vs env steps, one row per rollout per run;
  learning-rounds.csv  one row per feedback round (labels, reward-model accuracy, class counts);
  learning-<env>.png   mean ± standard error over seeds per condition;
and the `## Learning` section of `--markdown` (default docs/benchmarks.md), between the
`<!-- learning:start -->` and `<!-- learning:end -->` markers; text between
`<!-- learning-notes:start -->` and `<!-- learning-notes:end -->` in it is kept.

`--quick` is a smoke size (one env, two conditions, one seed, a few thousand steps) that writes
under data/learning-quick/ unless `--out` says otherwise, and no markdown unless asked.
`--replot` rebuilds the figures and table from an existing learning-runs.csv; `--merge` keeps
the runs already there and runs only the missing ones (to resume, or to add conditions such as
`--reward-option class_balance=inverse_frequency`, which reruns each RbRL n with that
RewardModelConfig field changed). `--take DIR` puts the runs of another `--out` folder (runs
made in parts, or on another machine) into `--out`'s CSVs, replacing runs of the same env,
condition and seed only with `--retire PREFIX`, which keeps the replaced rows in
`PREFIX-runs.csv` and `PREFIX-rounds.csv`; then it rebuilds as `--replot` does.
"""

from __future__ import annotations

import trainer  # noqa: F401  (sets MUJOCO_GL before anything loads mujoco)

import argparse
import concurrent.futures as futures
import csv
import dataclasses
import json
import math
import multiprocessing
import os
import platform
import shlex
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import md_table

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_ENVS = ("HalfCheetah-v5", "Hopper-v5")
DEFAULT_CLASSES = (2, 3, 4, 5, 6)
# The paper's Walker (DeepMind Control) never ends an episode early. Walker2d-v5 by default ends
# one when the walker falls; with a learned reward that leaks the task through the episode length
# and, since segments never cross an episode's end, the reward model would never see a fall.
# `--terminate` keeps the envs' own termination.
NO_TERMINATION = {"Walker2d-v5": {"terminate_when_unhealthy": False}, "Hopper-v5": {"terminate_when_unhealthy": False}}
SECTION_START, SECTION_END = "<!-- learning:start -->", "<!-- learning:end -->"
NOTES_START, NOTES_END = "<!-- learning-notes:start -->", "<!-- learning-notes:end -->"

RUN_FIELDS = (
    "env", "condition", "seed", "env_steps", "true_return", "episodes", "true_return_last100",
    "labels_used", "queries_asked", "reward_accuracy", "reward_spearman", "wall_s",
)
ROUND_FIELDS = (
    "env", "condition", "seed", "env_steps", "labels_total", "reward_loss", "reward_accuracy",
    "reward_spearman", "class_counts", "train_s",
)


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
            if size.preference:
                configs.append(SyntheticConfig(feedback="preference", **common))
            for n in size.classes:
                configs.append(SyntheticConfig(feedback="rating", n_classes=n, **common))
            for section, key, value in overrides:
                changed = {**common, section: {**common.get(section, {}), key: value}}
                for n in size.classes:
                    configs.append(SyntheticConfig(feedback="rating", n_classes=n, **changed))
            for selection in query_selections:
                for n in size.classes:
                    configs.append(SyntheticConfig(feedback="rating", n_classes=n, query_selection=selection, **common))
            for window in scale_windows:
                for n in size.classes:
                    noise = RatingNoise(scale_window=window)
                    configs.append(SyntheticConfig(feedback="rating", n_classes=n, rating_noise=noise, **common))
    return configs


# What --run-option may change: the worker's own settings a synthetic run leaves free.
RUN_OPTIONS = ("pool_size",)


def _parse_override(option: str, *, section: str = "reward") -> tuple[str, Any]:
    from trainer.rl.configs import RewardModelConfig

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


# ---------------------------------------------------------------------------------------------
# Files


def write_rows(path: Path, rows: Iterable[dict[str, Any]], fields: Sequence[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(fields), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(row[k]) for k in fields})
    tmp.replace(path)


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def _key(row: dict[str, Any]) -> tuple[str, str, int]:
    return (row["env"], row["condition"], int(row["seed"]))


def _by_run(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, str, int], list[dict[str, Any]]]:
    """Rows grouped by run (env, condition, seed), in their order."""
    grouped: dict[tuple[str, str, int], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        grouped[_key(row)].append(row)
    return grouped


def read_csv_rows(path: Path) -> list[dict[str, str]]:
    """A CSV's rows as strings (written back unchanged by --merge and --take)."""
    with path.open(newline="") as f:
        return [dict(row) for row in csv.DictReader(f)]


@dataclass(frozen=True)
class Taken:
    """The rows of --out's CSVs after `take_runs`, and those of the runs they replace."""

    runs: list[dict[str, str]]
    rounds: list[dict[str, str]]
    retired_runs: list[dict[str, str]]
    retired_rounds: list[dict[str, str]]
    replaced: list[tuple[str, str, int]]
    added: list[tuple[str, str, int]]
    unchanged: list[tuple[str, str, int]]
    """Runs whose rows are already there as they are (a folder taken again as it grows)."""


def take_runs(
    runs: Sequence[dict[str, str]], rounds: Sequence[dict[str, str]],
    new_runs: Sequence[dict[str, str]], new_rounds: Sequence[dict[str, str]],
) -> Taken:
    """Every run of the new rows goes in; a run already there with its env, condition and seed
    is replaced, and its rows are returned apart so they can be kept (rows are CSV strings,
    written back unchanged). A run whose rows are already there, the same rows, stays as it is."""
    old_runs, fresh = _by_run(runs), _by_run(new_runs)
    unchanged = {key for key, rows in fresh.items() if old_runs.get(key) == rows}
    new_keys = set(fresh) - unchanged
    old_keys = set(old_runs)
    return Taken(
        runs=[row for row in runs if _key(row) not in new_keys] + [r for r in new_runs if _key(r) in new_keys],
        rounds=[row for row in rounds if _key(row) not in new_keys] + [r for r in new_rounds if _key(r) in new_keys],
        retired_runs=[row for row in runs if _key(row) in new_keys],
        retired_rounds=[row for row in rounds if _key(row) in new_keys],
        replaced=sorted(new_keys & old_keys),
        added=sorted(new_keys - old_keys),
        unchanged=sorted(unchanged),
    )


def take_from(source: Path, out: Path, retire: Path | None) -> Taken:
    """`--take`: the runs of another --out folder's CSVs into --out's, replacing those with the
    same env, condition and seed; the replaced runs' rows are appended to `<retire>-runs.csv` and
    `<retire>-rounds.csv`. Replacing without `retire` is refused and writes nothing."""
    def rows(path: Path) -> list[dict[str, str]]:
        return read_csv_rows(path) if path.exists() else []

    taken = take_runs(rows(out / "learning-runs.csv"), rows(out / "learning-rounds.csv"),
                      rows(source / "learning-runs.csv"), rows(source / "learning-rounds.csv"))
    if not taken.replaced and not taken.added and not taken.unchanged:
        raise SystemExit(f"--take: {source / 'learning-runs.csv'} holds no runs")
    if taken.replaced and retire is None:
        names = ", ".join(f"{condition_label(c)} seed {s} ({e})" for e, c, s in taken.replaced)
        raise SystemExit(f"--take would replace runs already in {out}: {names}; give --retire PREFIX "
                         "to keep their rows in PREFIX-runs.csv and PREFIX-rounds.csv")
    if taken.replaced:
        assert retire is not None
        for suffix, fields, retired in (("runs", RUN_FIELDS, taken.retired_runs),
                                        ("rounds", ROUND_FIELDS, taken.retired_rounds)):
            path = retire.with_name(f"{retire.name}-{suffix}.csv")
            write_rows(path, [*rows(path), *retired], fields)
    write_rows(out / "learning-runs.csv", taken.runs, RUN_FIELDS)
    write_rows(out / "learning-rounds.csv", taken.rounds, ROUND_FIELDS)
    return taken


def read_runs(path: Path) -> list[dict[str, Any]]:
    """learning-runs.csv back into runs: {env, condition, seed, rows, wall_s}."""
    parsed: list[dict[str, Any]] = []
    for raw in read_csv_rows(path):
        row: dict[str, Any] = raw  # a fresh dict per row: parsed in place
        row["seed"] = int(row["seed"])
        for k in ("env_steps", "episodes", "labels_used", "queries_asked"):
            row[k] = int(row[k])
        for k in ("true_return", "true_return_last100", "reward_accuracy", "reward_spearman", "wall_s"):
            row[k] = float(row[k]) if row[k] != "" else math.nan
        parsed.append(row)
    return [
        {"env": e, "condition": c, "seed": s, "rows": rows, "wall_s": rows[-1]["wall_s"], "rounds": []}
        for (e, c, s), rows in _by_run(parsed).items()
    ]


# ---------------------------------------------------------------------------------------------
# Summaries


def final_return(rows: Sequence[dict[str, Any]], episodes: int) -> float:
    """Episode-weighted mean true return over the last rollouts in which episodes ended, as few
    as hold at least `episodes` episodes (all of them if fewer). Counting episodes, not
    rollouts, gives runs of 1 env (an episode ends in one rollout of two) and of 8 envs (8
    episodes end together) the same window."""
    with_episodes = [r for r in rows if r["episodes"] > 0 and not math.isnan(r["true_return"])]
    tail: list[dict[str, Any]] = []
    for row in reversed(with_episodes):
        tail.append(row)
        if sum(r["episodes"] for r in tail) >= episodes:
            break
    if not tail:
        return math.nan
    weights = np.array([r["episodes"] for r in tail], dtype=float)
    return float(np.average([r["true_return"] for r in tail], weights=weights))


def _largest_class_share(run: dict[str, Any]) -> float:
    """Share of a rating run's labels in its most frequent class, after its last round."""
    rounds = run.get("rounds") or []
    if not rounds:
        return math.nan
    counts = [int(c) for c in str(rounds[-1]["class_counts"]).split()]
    return max(counts) / sum(counts) if sum(counts) else math.nan


ONE_CLASS_SHARE = 0.9
"""A round "says one thing" when this share or more of its new labels fall in one class."""
CLASS_SPREAD_GOAL = 0.25
"""The class-spread goal (docs/benchmarks.md, "Learning"): at most this share of an env's rating
rounds say one thing."""


def one_class_rounds(run: dict[str, Any]) -> tuple[int, int]:
    """(rounds whose new labels fall ONE_CLASS_SHARE or more in one class, rounds with new labels)
    of a rating run; a round's new labels are the difference of consecutive `class_counts`."""
    previous: np.ndarray | None = None
    one_class = total = 0
    for round_ in run.get("rounds") or []:
        counts = np.array([int(c) for c in str(round_["class_counts"]).split()])
        new = counts - previous if previous is not None else counts
        previous = counts
        if new.sum() <= 0:
            continue
        total += 1
        one_class += int(new.max() >= ONE_CLASS_SHARE * new.sum())
    return one_class, total


def _first_return(rows: Sequence[dict[str, Any]]) -> float:
    first = next((r for r in rows if r["episodes"] > 0 and not math.isnan(r["true_return"])), None)
    return first["true_return"] if first else math.nan


def _mean_se(values: Sequence[float]) -> tuple[float, float]:
    array = np.array([v for v in values if not math.isnan(v)], dtype=float)
    if array.size == 0:
        return math.nan, math.nan
    se = float(array.std(ddof=1) / math.sqrt(array.size)) if array.size > 1 else math.nan
    return float(array.mean()), se


def _condition_order(condition: str) -> tuple[int, int, str]:
    if condition.startswith("rating-"):
        n = int(condition[len("rating-"):].split("+")[0])
        return (0, n, condition)
    return (1 if condition == "preference" else 2, 0, condition)


def summarize(runs: Sequence[dict[str, Any]], *, episodes: int) -> list[dict[str, Any]]:
    """One row per (env, condition): final return mean ± SE over seeds, vs the ceiling."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for run in runs:
        groups[(run["env"], run["condition"])].append(run)
    start: dict[str, float] = {}
    for env in {e for e, _ in groups}:
        # The first episodes of a run come from the (nearly) untrained policy: the common start.
        firsts = [_first_return(r["rows"]) for r in runs if r["env"] == env]
        start[env] = _mean_se(firsts)[0]
    summary = []
    for (env, condition), members in groups.items():
        finals = [final_return(r["rows"], episodes) for r in members]
        mean, se = _mean_se(finals)
        last_rows = [r["rows"][-1] for r in members]
        summary.append(
            {
                "env": env,
                "condition": condition,
                "seeds": len(members),
                "final_mean": mean,
                "final_se": se,
                "finals": finals,
                "labels_used": float(np.mean([r["labels_used"] for r in last_rows])),
                "queries_asked": float(np.mean([r["queries_asked"] for r in last_rows])),
                "reward_accuracy": _mean_se([r["reward_accuracy"] for r in last_rows])[0],
                "reward_spearman": _mean_se([r["reward_spearman"] for r in last_rows])[0],
                "reward_spearman_se": _mean_se([r["reward_spearman"] for r in last_rows])[1],
                "largest_class": _mean_se([_largest_class_share(r) for r in members])[0]
                if condition.startswith("rating-")
                else math.nan,
                "one_class_rounds": tuple(map(sum, zip(*(one_class_rounds(r) for r in members))))
                if condition.startswith("rating-")
                else (0, 0),
                "wall_s": float(np.mean([r["wall_s"] for r in members])),
                "steps": int(max(r["rows"][-1]["env_steps"] for r in members)),
                "start": start[env],
            }
        )
    for row in summary:
        ceiling = next((s for s in summary if s["env"] == row["env"] and s["condition"] == "true-reward"), None)
        c, c_se = (ceiling["final_mean"], ceiling["final_se"]) if ceiling else (math.nan, math.nan)
        gap = c - row["start"]
        # Only a ceiling that clearly learnt (above the start by two standard errors) is a yardstick.
        row["ceiling_learnt"] = bool(gap > 2 * (c_se if not math.isnan(c_se) else 0.0) and gap > 0)
        row["fraction"] = row["final_mean"] / c if row["ceiling_learnt"] and c > 0 else math.nan
        row["normalized"] = (row["final_mean"] - row["start"]) / gap if row["ceiling_learnt"] else math.nan
    summary.sort(key=lambda s: (s["env"], _condition_order(s["condition"])))
    return summary


CLAIM_NORMALIZED = 0.7
"""The claim's bar (docs/benchmarks.md, "Learning"): RbRL at its best n reaches this share of the
true-reward PPO's improvement over the untrained policy, and at least PbRL's final return."""
CLAIM_SEEDS = 3
"""Seeds each of the claim's three conditions needs before it counts as answered over seeds."""


@dataclass(frozen=True)
class Claim:
    """The learning claim on one env, from `summarize`'s rows (all at equal steps and labels)."""

    env: str
    best: str
    """The RbRL condition with the highest mean final return (chosen on these same runs)."""
    best_seeds: int
    normalized: float
    normalized_se: float
    """Over the best condition's seeds, the ceiling and the start held fixed."""
    reaches_bar: bool
    preference_seeds: int
    difference: float
    """Best RbRL's mean final return − PbRL's (nan without PbRL runs)."""
    difference_se: float
    at_least_preference: bool | None
    over_seeds: bool
    """Each of the three conditions (best RbRL, PbRL, the ceiling) has CLAIM_SEEDS seeds or more."""


def learning_claim(summary: Sequence[dict[str, Any]], env: str) -> Claim | None:
    """The claim on `env`, or None where it cannot be asked (no plain RbRL runs, or a ceiling
    that did not clearly learn). RbRL runs with an option (`rating-4+...`) are diagnostics and
    take no part."""
    rows = [s for s in summary if s["env"] == env]
    ratings = [s for s in rows if s["condition"].startswith("rating-") and "+" not in s["condition"]]
    ceiling = next((s for s in rows if s["condition"] == "true-reward"), None)
    if not ratings or ceiling is None or not ceiling["ceiling_learnt"]:
        return None
    best = max(ratings, key=lambda s: s["final_mean"])
    gap = ceiling["final_mean"] - best["start"]
    per_seed = [(f - best["start"]) / gap for f in best["finals"]]
    normalized, normalized_se = _mean_se(per_seed)
    preference = next((s for s in rows if s["condition"] == "preference"), None)
    if preference is None:
        difference = difference_se = math.nan
        at_least: bool | None = None
    else:
        difference = best["final_mean"] - preference["final_mean"]
        difference_se = math.hypot(best["final_se"], preference["final_se"])
        at_least = bool(difference >= 0)
    seeds = [best["seeds"], ceiling["seeds"]] + ([preference["seeds"]] if preference else [])
    return Claim(
        env=env, best=best["condition"], best_seeds=best["seeds"], normalized=normalized,
        normalized_se=normalized_se, reaches_bar=bool(normalized >= CLAIM_NORMALIZED),
        preference_seeds=preference["seeds"] if preference else 0, difference=difference,
        difference_se=difference_se, at_least_preference=at_least,
        over_seeds=preference is not None and min(seeds) >= CLAIM_SEEDS,
    )


def claim_text(claim: Claim) -> str:
    """One paragraph: each half of the claim with its figure and whether it is met."""
    best = condition_label(claim.best)
    met = {True: "**met**", False: "**not met**"}
    text = (
        f"**The claim** (RbRL at its best n reaches ≥ {CLAIM_NORMALIZED} of PPO-on-true-reward's improvement "
        "over the untrained policy, and at least PbRL's final return, at equal steps and labels): "
        f"the best n on these runs is {best} ({claim.best_seeds} seed{'s' if claim.best_seeds != 1 else ''}), "
        f"normalized {_pm(claim.normalized, claim.normalized_se, 2)}: {met[claim.reaches_bar]}; "
    )
    if claim.at_least_preference is None:
        text += "no PbRL runs to compare with."
    else:
        if math.isnan(claim.difference_se):
            noise = "no standard error: a side has one seed"
        elif abs(claim.difference) > 2 * claim.difference_se:
            noise = "beyond two standard errors"
        else:
            noise = "within two standard errors"
        text += (
            f"against PbRL ({claim.preference_seeds} seed{'s' if claim.preference_seeds != 1 else ''}), "
            f"{best} − PbRL = {_pm(claim.difference, claim.difference_se)} ({noise}): "
            f"{met[claim.at_least_preference]}."
        )
    if claim.over_seeds:
        text += f" Every condition it names has {CLAIM_SEEDS} seeds or more: answered over seeds."
    else:
        text += f" Not answered over seeds yet: it needs {CLAIM_SEEDS} seeds of each condition it names."
    return text


def class_spread_text(summary: Sequence[dict[str, Any]], env: str) -> str | None:
    """The class-spread goal on `env` over its plain rating runs, or None without any."""
    counts = [s["one_class_rounds"] for s in summary if s["env"] == env
              and s["condition"].startswith("rating-") and "+" not in s["condition"]]
    one, total = (sum(c[0] for c in counts), sum(c[1] for c in counts))
    if not total:
        return None
    met = "**met**" if one <= CLASS_SPREAD_GOAL * total else "**not met**"
    return (
        f"**Class spread** (at most {CLASS_SPREAD_GOAL:.0%} of the rating rounds put {ONE_CLASS_SHARE:.0%} or more "
        f"of their new labels in one class): {one} of {total} rounds ({one / total:.0%}): {met}."
    )


def learning_curves(runs: Sequence[dict[str, Any]], bin_steps: int) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
    """Per (env, condition): bin centres, mean and SE over seeds of each run's binned return.

    A run's value in a bin is the episode-weighted mean return of the episodes that ended in it.
    """
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for run in runs:
        groups[(run["env"], run["condition"])].append(run)
    curves = {}
    for key, members in groups.items():
        n_bins = max(math.ceil(max(r["rows"][-1]["env_steps"] for r in members) / bin_steps), 1)
        per_run = np.full((len(members), n_bins), np.nan)
        for i, run in enumerate(members):
            sums, counts = np.zeros(n_bins), np.zeros(n_bins)
            for row in run["rows"]:
                if row["episodes"] > 0 and not math.isnan(row["true_return"]):
                    b = min((row["env_steps"] - 1) // bin_steps, n_bins - 1)
                    sums[b] += row["true_return"] * row["episodes"]
                    counts[b] += row["episodes"]
            per_run[i] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
        valid = np.isfinite(per_run)
        n = valid.sum(axis=0)
        mean = np.where(n > 0, np.nansum(per_run, axis=0) / np.maximum(n, 1), np.nan)
        with np.errstate(invalid="ignore"):
            sd = np.array([np.nanstd(per_run[:, b], ddof=1) if n[b] > 1 else np.nan for b in range(n_bins)])
        se = sd / np.sqrt(np.maximum(n, 1))
        centres = (np.arange(n_bins) + 0.5) * bin_steps
        curves[key] = (centres, mean, se, len(members))
    return curves


def env_slug(env_id: str) -> str:
    """An env id as a file name: "dm_control/walker-walk-v0" -> "dm_control-walker-walk-v0"."""
    return env_id.replace("/", "-")


def plot(runs: Sequence[dict[str, Any]], out_dir: Path, *, bin_steps: int) -> list[Path]:
    """learning-<env>.png per env: mean ± SE over seeds of the ground-truth return.

    Runs with a reward-model option (conditions "rating-4+...") go to a second figure,
    learning-<env>-options.png, beside the plain runs of the same n.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = learning_curves(runs, bin_steps)
    cmap = plt.get_cmap("viridis")
    paths = []
    for env in sorted({env for env, _ in curves}):
        conditions = sorted((c for e, c in curves if e == env), key=_condition_order)
        ratings = sorted({c.split("+")[0] for c in conditions if c.startswith("rating-")}, key=_condition_order)
        options = sorted({c.split("+", 1)[1] for c in conditions if "+" in c})
        figures = [("", [c for c in conditions if "+" not in c])]
        if options:
            with_options = {c.split("+")[0] for c in conditions if "+" in c}
            figures.append(("-options", [c for c in conditions if c.split("+")[0] in with_options]))
        for suffix, shown in figures:
            fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
            for condition in shown:
                x, mean, se, n_runs = curves[(env, condition)]
                if condition.startswith("rating-"):
                    shade = ratings.index(condition.split("+")[0]) / max(len(ratings) - 1, 1)
                    variant = condition.split("+", 1)[1] if "+" in condition else None
                    ls = ["-.", ":", (0, (5, 1))][options.index(variant) % 3] if variant else "-"
                    style = dict(color=cmap(0.05 + 0.85 * shade), lw=1.6, ls=ls)
                elif condition == "preference":
                    style = dict(color="#d62728", lw=2.2, ls="--")
                else:
                    style = dict(color="0.35", lw=2.0, ls=":")
                ok = np.isfinite(mean)
                ax.plot(x[ok], mean[ok], label=f"{condition_label(condition)} ({n_runs})", **style)
                band = ok & np.isfinite(se)
                ax.fill_between(x[band], (mean - se)[band], (mean + se)[band], color=style["color"], alpha=0.15, lw=0)
            title = "reward-model options" if suffix else "ground-truth episode return"
            ax.set_title(f"{env}: {title} (mean ± s.e. over seeds)", fontsize=10)
            ax.set_xlabel("environment steps")
            ax.set_ylabel("true episode return")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7 if suffix else 8, ncol=2 if not suffix else 1, loc="best")
            fig.tight_layout()
            path = out_dir / f"learning-{env_slug(env)}{suffix}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(path)
            plt.close(fig)
            paths.append(path)
    return paths


# ---------------------------------------------------------------------------------------------
# Markdown


def machine_info() -> dict[str, Any]:
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
        torch_version = torch.__version__
    except Exception:  # pragma: no cover - torch is a dependency
        gpu, torch_version = "unknown", "unknown"
    return {"cpu": cpu, "cores": os.cpu_count(), "gpu": gpu, "python": platform.python_version(), "torch": torch_version}


def _pct(value: float) -> str:
    return "–" if value is None or math.isnan(value) else f"{100 * value:.0f}%"


def _pm(mean: float, se: float, digits: int = 0) -> str:
    """"mean ± se", or "mean" alone (one seed), or "–" (no value)."""
    if mean is None or math.isnan(mean):
        return "–"
    return _num(mean, digits) + (f" ± {_num(se, digits)}" if se is not None and not math.isnan(se) else "")


def _num(value: float, digits: int = 0) -> str:
    return "–" if value is None or math.isnan(value) else f"{value:,.{digits}f}"


def compare_at_steps(
    before: Sequence[dict[str, Any]], after: Sequence[dict[str, Any]], *, steps: int, episodes: int,
) -> list[dict[str, Any]]:
    """Final returns at `steps` env steps of the (env, condition)s both sets of runs hold, e.g.
    the same conditions on old and new trainer settings: each run's rows up to `steps` (a longer
    run's first `steps` are a run of that length: nothing in a run depends on its total), mean ±
    s.e. over seeds, and the difference with its standard error."""
    def finals(runs: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[float]]:
        out: dict[tuple[str, str], list[float]] = defaultdict(list)
        for run in runs:
            rows = [r for r in run["rows"] if r["env_steps"] <= steps]
            if rows and rows[-1]["env_steps"] >= steps - 1024:  # reached `steps` (to a rollout or two)
                out[(run["env"], run["condition"])].append(final_return(rows, episodes))
        return out

    old, new = finals(before), finals(after)
    rows = []
    for key in sorted(old.keys() & new.keys(), key=lambda k: (k[0], _condition_order(k[1]))):
        (a, a_se), (b, b_se) = _mean_se(old[key]), _mean_se(new[key])
        diff_se = math.sqrt(a_se**2 + b_se**2) if not (math.isnan(a_se) or math.isnan(b_se)) else math.nan
        rows.append({
            "env": key[0], "condition": key[1], "before": a, "before_se": a_se, "before_seeds": len(old[key]),
            "after": b, "after_se": b_se, "after_seeds": len(new[key]), "difference": b - a,
            "difference_se": diff_se,
            # Within noise: the difference is under two of its standard errors.
            "within_noise": bool(abs(b - a) < 2 * diff_se) if not math.isnan(diff_se) else None,
        })
    return rows


def comparison_table(rows: Sequence[dict[str, Any]], *, steps: int) -> str:
    headers = ["env", "condition", f"before, at {steps:,} steps", "seeds", "after", "seeds",
               "after − before", "within 2 s.e."]
    body = [
        [r["env"], condition_label(r["condition"]), _pm(r["before"], r["before_se"]), r["before_seeds"],
         _pm(r["after"], r["after_se"]), r["after_seeds"], _pm(r["difference"], r["difference_se"]),
         {True: "yes", False: "no", None: "–"}[r["within_noise"]]]
        for r in rows
    ]
    return md_table(headers, body, align="llrrrrrl")


def markdown_section(
    summary: Sequence[dict[str, Any]],
    *,
    commands: Sequence[str],
    size: Size | None,
    machine_line: str,
    images: Sequence[Path],
    markdown_path: Path,
    notes: str,
    terminate: bool,
) -> str:
    lines = [SECTION_START, ""]
    lines += [
        "The paper's synthetic experiment (§5) run through the product: each learned-reward run is a run of "
        "the worker (`trainer.worker`: its query selection, clip process, retraining and checkpoints) on a "
        "SQLite database of its own, whose queries an oracle teacher answers as a participant through the web "
        "app's own labelling service (`research.synthetic.run_synthetic`; ratings bin the true segment return "
        "over `research.teachers.DEFAULT_RANGES`; preferences pick the larger true return). Every condition has "
        "the same label budget and schedule (a preference label is one pair of 50-step segments), the same PPO "
        "steps and the same PPO settings (each env's preset: rl-baselines3-zoo's for gymnasium's tasks, BPref's, "
        "the paper's, for DeepMind Control's; `trainer.config.PPO_PRESETS`), "
        "against PPO on the env's own reward (the ceiling). At each rollout end the learner waits until the "
        "teacher has given what the schedule allows by then, and for the retraining those labels start, so the "
        "labels come at the same env steps on any machine. The clip process renders every query's clip as for "
        "people, at 64×64 and 5 frames a second (`ORACLE_RENDER`; runs started before 2026-12-19 20:00 UTC "
        "rendered the default 256×256 at 20): the teacher reads true returns, so the size changes no label, "
        "only the time the clips take from the learner.",
        "",
        "Commands that produced the files (a new run's line gives its wall time and the machine's 1-minute load "
        "average; later ones added runs with `--merge`, and this file's git history keeps the lines of earlier parts):",
        "",
        "```",
        *commands,
        "```",
        "",
    ]
    if size is not None:
        lines += [
            f"- Size: {', '.join(sorted({s['env'] for s in summary}))}; {size.seeds} seeds; {size.steps:,} PPO env "
            "steps per run (each env's PPO preset, `trainer.config.default_ppo_preset`; an env's table gives its "
            "runs' own steps); "
            f"label budget {size.label_budget} ({size.labels_per_round} per round, first round at "
            f"{size.first_feedback:,} steps, then every {size.feedback_every:,}); the worker's default "
            "reward ensemble (`RewardModelConfig`), retrained once per round. "
            "The paper trains 4 M steps with 1,000–2,000 labels.",
        ]
    if not terminate and any(s["env"] in NO_TERMINATION for s in summary):
        lines.append(
            "- Walker2d-v5 and Hopper-v5 run with `terminate_when_unhealthy=False` in every condition (fixed "
            "1,000-step episodes, like the paper's DeepMind Control tasks): a learned reward cannot lean on the "
            "episode's length, and the true return still pays the healthy bonus only while upright."
        )
    lines += [
        "- Final return: episode-weighted mean ground-truth return over each run's last rollouts in which "
        "episodes ended, as few as hold "
        + (f"{size.final_episodes} " if size is not None else "")
        + "episodes, "
        "then mean ± standard error over seeds. *Fraction of ceiling* is final ÷ the true-reward PPO's final; "
        "*normalized* is (final − start) ÷ (ceiling − start), start being the mean return of the first episodes "
        "of all the env's runs (the untrained policy), which is fairer where returns are negative. Reward-model accuracy is on the training labels "
        "after the last round; *largest class* is the share of a rating run's labels in its most frequent "
        "class (class imbalance); *one-class rounds* counts the rounds, over all seeds, whose new labels fall "
        f"{ONE_CLASS_SHARE:.0%} or more in one class; Spearman (mean ± s.e. over seeds) is predicted vs true return of up to 500 "
        "unlabelled pool segments after the last round: held-out reward-model quality.",
        machine_line,
        "",
    ]
    for env in sorted({s["env"] for s in summary}):
        steps = sorted({s["steps"] for s in summary if s["env"] == env})
        lines += [
            f"### {env}",
            "",
            # Envs may run to different sizes (the Size line gives the command's default).
            f"Env steps per run: {' or '.join(f'{n:,}' for n in steps)}.",
            "",
            "| condition | seeds | final return | per seed | fraction of ceiling | normalized | labels used | "
            "largest class | one-class rounds | reward acc. | Spearman | wall time / run |",
            "| :--- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for s in (s for s in summary if s["env"] == env):
            one, rounds = s["one_class_rounds"]
            lines.append(
                f"| {condition_label(s['condition'])} | {s['seeds']} | {_pm(s['final_mean'], s['final_se'])} "
                f"| {' · '.join(_num(f) for f in s['finals'])} "
                f"| {_num(s['fraction'], 2)} | {_num(s['normalized'], 2)} | {_num(s['labels_used'])} "
                f"| {_pct(s['largest_class'])} | {f'{one} of {rounds}' if rounds else '–'} "
                f"| {_num(s['reward_accuracy'], 2)} "
                f"| {_pm(s['reward_spearman'], s['reward_spearman_se'], 2)} | {_num(s['wall_s'])} s |"
            )
        ceiling = next((s for s in summary if s["env"] == env and s["condition"] == "true-reward"), None)
        if ceiling is not None and not ceiling["ceiling_learnt"]:
            lines += [
                "",
                f"PPO on the true reward ended at {_num(ceiling['final_mean'])} ± {_num(ceiling['final_se'])} from a "
                f"start of {_num(ceiling['start'])}: not clearly above it (two standard errors), so no fraction of "
                "the ceiling is given.",
            ]
        claim = learning_claim(summary, env)
        if claim is not None:
            lines += ["", claim_text(claim)]
        spread = class_spread_text(summary, env)
        if spread:
            lines += ["", spread]
        lines.append("")
        for image in (p for p in images if p.name in (f"learning-{env_slug(env)}.png", f"learning-{env_slug(env)}-options.png")):
            rel = os.path.relpath(image, markdown_path.parent)
            what = "with reward-model options" if image.stem.endswith("-options") else "learning curves"
            lines += [f"![{env} {what}]({rel})", ""]
    lines += [NOTES_START, notes.strip("\n"), NOTES_END, "", SECTION_END]
    return "\n".join(lines) + "\n"


def existing_commands(path: Path | None) -> list[str]:
    """The command lines in the code block of the existing section (for --merge and --replot)."""
    if path is None or not path.exists():
        return []
    text = path.read_text()
    start, end = text.find(SECTION_START), text.find(SECTION_END)
    if start < 0 or end < start:
        return []
    body = text[start:end].split("```")
    return [line for line in body[1].splitlines() if line.strip()] if len(body) >= 3 else []


def machine_line(machine: dict[str, Any], jobs: int) -> str:
    """The section's line on the machine that ran the benchmark (`machine_info`)."""
    return (
        f"- Machine: {machine['cpu']}, {machine['cores']} cores, GPU: {machine['gpu']}; Python {machine['python']}, "
        f"torch {machine['torch']}; {jobs} job(s) in parallel, 1 torch thread each; other work shared the "
        "machine (see the load averages above)."
    )


def existing_machine_line(path: Path | None) -> str | None:
    """The Machine line of the existing section: --replot keeps it, since the machine that
    replots is not the one that ran (a line edited by hand, for runs from several machines,
    stays as written)."""
    if path is None or not path.exists():
        return None
    text = path.read_text()
    start, end = text.find(SECTION_START), text.find(NOTES_START)
    return next((line for line in text[start:end].splitlines() if line.startswith("- Machine:")), None)


def existing_notes(path: Path) -> str:
    if not path.exists():
        return ""
    text = path.read_text()
    start, end = text.find(NOTES_START), text.find(NOTES_END)
    if start < 0 or end < start:
        return ""
    return text[start + len(NOTES_START) : end].strip("\n")


def update_markdown(path: Path, section: str) -> None:
    """Replace what lies between the learning markers (or append `## Learning` and them).

    The `## Learning` heading stays outside the markers, so a tool that rewrites another
    `## ` section up to the next heading never takes the start marker with it. Nothing else
    in the file changes.
    """
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    start, end = text.find(SECTION_START), text.find(SECTION_END)
    if start >= 0 and end > start:
        text = text[:start] + section.rstrip("\n") + text[end + len(SECTION_END) :]
    else:
        text = text.rstrip("\n") + "\n\n## Learning\n\n" + section
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text if text.endswith("\n") else text + "\n")
    tmp.replace(path)


# ---------------------------------------------------------------------------------------------
# CLI


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.learning", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smoke size: one env, two conditions, one seed")
    p.add_argument("--envs", nargs="+", help=f"default {' '.join(DEFAULT_ENVS)}")
    p.add_argument("--classes", nargs="+", type=int, help="RbRL rating classes n (default 2 3 4 5 6)")
    p.add_argument("--seeds", type=int, help="seeds per condition (default 3)")
    p.add_argument("--seed0", type=int, default=0, help="first seed")
    p.add_argument("--steps", type=int, help="PPO env steps per run")
    p.add_argument("--budget", type=int, help="label budget per run (queries; a pair counts one)")
    p.add_argument("--per-round", type=int, help="queries per feedback round")
    p.add_argument("--feedback-every", type=int, help="env steps between feedback rounds")
    p.add_argument("--first-feedback", type=int, help="env steps before the first round")
    p.add_argument("--via", choices=("store", "http"), default="store",
                   help="the teacher answers through the web app's services in process (default) or its HTTP API")
    p.add_argument("--work", type=Path, help="where each run keeps what resuming needs (default data/learning)")
    p.add_argument("--conditions", nargs="+", metavar="NAME",
                   help="run only these conditions (e.g. true-reward preference rating-4)")
    p.add_argument("--no-preference", action="store_true", help="leave PbRL out")
    p.add_argument("--no-ceiling", action="store_true", help="leave PPO on the true reward out")
    p.add_argument(
        "--reward-option", action="append", default=[], metavar="FIELD=VALUE",
        help="also run every RbRL condition with this RewardModelConfig field changed (repeatable)",
    )
    p.add_argument(
        "--run-option", action="append", default=[], metavar="FIELD=VALUE",
        help=f"also run every RbRL condition with this worker setting changed ({', '.join(RUN_OPTIONS)}; repeatable)",
    )
    p.add_argument(
        "--scale-window", action="append", type=int, default=[], metavar="N",
        help="also run every RbRL condition with a rater whose scale spans the last N segments it rated "
        "(research.teachers.RatingNoise.scale_window; repeatable)",
    )
    p.add_argument(
        "--query-selection", action="append", default=[], metavar="RULE",
        help="also run every RbRL condition with this query selection (e.g. balanced; repeatable)",
    )
    p.add_argument("--terminate", action="store_true", help="keep Walker2d/Hopper's own early termination")
    p.add_argument("--progress-every", type=float, default=60.0, metavar="S",
                   help="print each run in progress (steps, labels, return, time left) every S seconds; 0: never")
    p.add_argument("--jobs", type=int, default=2, help="runs in parallel (default 2, the cores here)")
    p.add_argument("--out", type=Path, help="where the CSVs and PNGs go (default docs/, or data/learning-quick)")
    p.add_argument("--markdown", type=Path, help="file whose Learning section to write (default docs/benchmarks.md)")
    p.add_argument("--no-markdown", action="store_true")
    p.add_argument("--replot", action="store_true", help="rebuild figures and table from --out's learning-runs.csv")
    p.add_argument(
        "--partial", action="store_true",
        help="write what the runs' folders under --work hold so far (runs stopped part-way, or still "
             "going) to --out's CSVs; trains nothing",
    )
    p.add_argument(
        "--compare", nargs=2, metavar=("BEFORE", "AFTER"),
        help="print the final returns at --steps of the conditions both sets of runs hold (e.g. old and new "
             "trainer settings), with their difference; each a learning-runs.csv or several joined by commas; "
             "runs nothing",
    )
    p.add_argument(
        "--merge", action="store_true",
        help="keep the runs already in --out's CSVs and run only those missing (resume, or add conditions)",
    )
    p.add_argument(
        "--take", type=Path, metavar="DIR",
        help="put the runs of DIR's CSVs (another --out, e.g. of runs made elsewhere) into --out's, replacing "
             "any with the same env, condition and seed, then rebuild as --replot does; trains nothing",
    )
    p.add_argument(
        "--retire", type=Path, metavar="PREFIX",
        help="with --take: append the replaced runs' rows to PREFIX-runs.csv and PREFIX-rounds.csv "
             "(e.g. docs/diagnostics/learning-old-defaults); required when --take replaces a run",
    )
    return p.parse_args(argv)


def size_from_args(args: argparse.Namespace) -> Size:
    base = QUICK_SIZE if args.quick else DEFAULT_SIZE
    changes = {
        "envs": tuple(args.envs) if args.envs else None,
        "classes": tuple(args.classes) if args.classes else None,
        "seeds": args.seeds,
        "steps": args.steps,
        "label_budget": args.budget,
        "labels_per_round": args.per_round,
        "feedback_every": args.feedback_every,
        "first_feedback": args.first_feedback,
    }
    size = dataclasses.replace(base, **{k: v for k, v in changes.items() if v is not None})
    if args.no_preference:
        size = dataclasses.replace(size, preference=False)
    if args.no_ceiling:
        size = dataclasses.replace(size, ceiling=False)
    return size


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    size = size_from_args(args)
    out = args.out or (ROOT / "data" / "learning-quick" if args.quick else ROOT / "docs")
    markdown = None if args.no_markdown else (args.markdown or (None if args.quick else ROOT / "docs" / "benchmarks.md"))
    command = "python -m benchmarks.learning" + "".join(
        " " + shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    runs_csv, rounds_csv = out / "learning-runs.csv", out / "learning-rounds.csv"
    loads: list[float] = [os.getloadavg()[0]]
    started = time.perf_counter()
    total_s: float | None = None

    if args.compare:
        before, after = ([run for path in paths.split(",") for run in read_runs(Path(path))] for paths in args.compare)
        rows = compare_at_steps(before, after, steps=size.steps, episodes=size.final_episodes)
        print(comparison_table(rows, steps=size.steps) if rows else "no condition is in both files at these steps")
        return 0 if rows else 1
    previous = existing_commands(markdown)
    rebuilt = args.replot or args.take is not None  # from the CSVs: nothing trains
    if args.take is not None:
        taken = take_from(args.take, out, args.retire)
        for verb, keys in (("replaced", taken.replaced), ("added", taken.added),
                           ("already there, as it is", taken.unchanged)):
            for env, condition, seed in keys:
                print(f"{verb}: {env} {condition_label(condition)} seed {seed}")
        if taken.replaced:
            print(f"the replaced runs' rows appended to {args.retire}-runs.csv and -rounds.csv")
    if rebuilt:
        runs = read_runs(runs_csv)
        rounds = read_csv_rows(rounds_csv) if rounds_csv.exists() else []
        for run in runs:
            run["rounds"] = [r for r in rounds if _key(r) == _key(run)]
        commands = previous or [command]
    else:
        from trainer.rl.envs import route_mujoco_warnings

        route_mujoco_warnings()
        configs = build_configs(
            size, terminate=args.terminate, seed0=args.seed0, reward_options=args.reward_option, quick=args.quick,
            via=args.via, run_options=args.run_option, scale_windows=args.scale_window,
            query_selections=args.query_selection,
        )
        if args.conditions:
            configs = [c for c in configs if condition_of(c) in args.conditions]
        work = args.work or (out / "runs" if args.quick else ROOT / "data" / "learning")
        if args.partial:
            partial = read_partial(configs, work)
            write_rows(runs_csv, (row for r in partial for row in r["rows"]), RUN_FIELDS)
            write_rows(rounds_csv, (row for r in partial for row in r["rounds"]), ROUND_FIELDS)
            for r in partial:
                print(f"{r['env']} {r['condition']} seed {r['seed']}: {r['rows'][-1]['env_steps']} steps, "
                      f"{len(r['rounds'])} rounds")
            print(f"wrote {runs_csv} and {rounds_csv}: {len(partial)} runs, as far as they went")
            return 0
        kept: list[dict[str, Any]] = []
        if args.merge and runs_csv.exists():
            kept = read_runs(runs_csv)
            kept_rounds = read_csv_rows(rounds_csv) if rounds_csv.exists() else []
            for run in kept:
                run["rounds"] = [r for r in kept_rounds if _key(r) == _key(run)]
            # A run that stopped short resumes from its folder; a finished one is kept.
            kept = [run for run in kept if run["rows"] and run["rows"][-1]["env_steps"] >= size.steps]
            have = {_key(run) for run in kept}
            configs = [c for c in configs if (c.env_id, condition_of(c), c.seed) not in have]
        print(f"{len(configs)} runs on {args.jobs} job(s), {len(kept)} kept; writing {runs_csv}", flush=True)
        done: list[dict[str, Any]] = list(kept)
        sampling = threading.Event()

        def sample_load() -> None:
            while not sampling.wait(30.0):
                loads.append(os.getloadavg()[0])

        threading.Thread(target=sample_load, daemon=True).start()
        if args.progress_every > 0:
            from benchmarks.progress import watch

            threading.Thread(
                target=watch, daemon=True, name="progress",
                args=(configs, lambda c: run_dir(work, c), lambda c: f"{c.env_id} {condition_of(c)} seed {c.seed}"),
                kwargs=dict(every_s=args.progress_every, stop=sampling, write=lambda line: print(line, flush=True)),
            ).start()

        def on_done(result: dict[str, Any], n_done: int, n_total: int) -> None:
            done.append(result)
            loads.append(os.getloadavg()[0])
            write_rows(runs_csv, (row for r in done for row in r["rows"]), RUN_FIELDS)
            write_rows(rounds_csv, (row for r in done for row in r["rounds"]), ROUND_FIELDS)
            final = final_return(result["rows"], size.final_episodes)
            print(
                f"[{n_done}/{n_total}] {time.perf_counter() - started:7.0f}s {result['env']} {result['condition']} "
                f"seed {result['seed']}: final return {final:.1f}, labels {result['rows'][-1]['labels_used']}, "
                f"{result['wall_s']:.0f}s, load {loads[-1]:.1f}",
                flush=True,
            )

        try:
            runs = kept + run_all(configs, jobs=args.jobs, work=work, on_done=on_done)
        finally:
            sampling.set()
        write_rows(runs_csv, (row for r in runs for row in r["rows"]), RUN_FIELDS)
        write_rows(rounds_csv, (row for r in runs for row in r["rounds"]), ROUND_FIELDS)
        total_s = time.perf_counter() - started
        note = (
            f"# {total_s / 60:.1f} min wall, {len(configs)} runs; load {min(loads):.1f}–{max(loads):.1f} "
            f"(mean {np.mean(loads):.1f})"
        )
        commands = [*(previous if args.merge else []), f"{command}  {note}"]

    bin_steps = max(2048, (size.steps // 12) // 2048 * 2048)
    images = plot(runs, out, bin_steps=bin_steps)
    summary = summarize(runs, episodes=size.final_episodes)
    for s in summary:
        print(
            f"{s['env']:16s} {condition_label(s['condition']):18s} final {s['final_mean']:8.1f} ± {s['final_se']:6.1f}"
            f"  ×ceiling {s['fraction']:.2f}  normalized {s['normalized']:.2f}  labels {s['labels_used']:.0f}"
            f"  acc {s['reward_accuracy']:.2f}  spearman {s['reward_spearman']:.2f}  {s['wall_s']:.0f}s/run"
        )
    if markdown is not None:
        # A rebuild keeps the Machine line: this machine did not run the runs.
        line = (existing_machine_line(markdown) if rebuilt else None) or machine_line(machine_info(), args.jobs)
        section = markdown_section(
            summary, commands=commands, size=size, machine_line=line, images=images, markdown_path=markdown,
            notes=existing_notes(markdown), terminate=args.terminate,
        )
        update_markdown(markdown, section)
        print(f"wrote the Learning section of {markdown}")
    print(f"wrote {runs_csv}, {rounds_csv} and {', '.join(str(p) for p in images)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
