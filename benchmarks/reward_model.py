"""Reward model: per-step inference beside an env step, and retraining time vs labels.

    .venv/bin/python -m benchmarks.reward_model [--quick] [--write-docs]

1. Inference: ``RewardEnsemble.predict_reward`` on one (1, 17) observation and (1, 6) action
   (what relabelling each env step would cost), in µs, beside one raw ``env.step`` of
   HalfCheetah-v5 (the baseline), interleaved; also under ``torch.inference_mode()``, the module
   path (``forward``), ``RewardSnapshot`` (trainer.rl.learned_reward: the frozen copy the worker
   uses), and both on a batch of ``CHUNK_STEPS`` rows (what ``RelabellingRolloutBuffer`` hands
   its background thread). In context: PPO rollouts and updates (the trainer's PPOConfig, one
   env) with each reward function relabelling the rollouts, and with none.
2. Retraining: one ``train_ratings`` round with the default RewardModelConfig for 100, 250,
   500, 1000 and 2000 labels (segments of T=30 steps, obs 17, act 6, 4 classes; ratings from
   a synthetic rule), from fresh weights ("first round") and then continuing with 10 more labels
   marked new (the worker's ``retrain_every``: "next round", with replay past ``replay_size``
   labels, beside the same round over all labels). Table + ``docs/reward-retraining.png``.
3. A cProfile of a round, and the measured effect of candidate fixes (more torch threads for
   the round, a smaller hidden layer, fewer epochs per round), each beside the default in the
   same run.

One core: pinned to one CPU and one torch thread (the trainer's PPOConfig.torch_threads);
``--no-pin`` leaves the affinity alone. The two-thread candidate runs unpinned by necessity.
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # thread pools read these when they load: before numpy and torch
    from benchmarks.common import single_thread_env

    single_thread_env()

import argparse
import cProfile
import dataclasses
import io
import pstats
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from benchmarks.common import (
    DOCS,
    ROOT,
    Machine,
    Stats,
    command_line,
    fmt,
    md_table,
    measure_interleaved,
    one_core,
    timed,
    update_section,
    versions,
)
from run_settings.sections import RewardModelConfig
from trainer.rl.envs import route_mujoco_warnings
from trainer.rl.reward_model import RewardEnsemble

from trainer.rl.learned_reward import CHUNK_STEPS, RewardSnapshot

SECTION = "Reward model"
PLOT = ROOT / "docs" / "reward-retraining.png"
ENV_ID = "HalfCheetah-v5"
OBS_DIM, ACT_DIM, T, N_CLASSES = 17, 6, 30, 4
LABELS = (100, 250, 500, 1000, 2000)
QUICK_LABELS = (40, 80)
# Label counts of the profile, the candidate fixes and the thread candidate (which can be many
# times slower on a loaded machine), and the replay candidate's labels per round.
# "replay": the curve's replay_size (the default; quick mode shrinks it so its path runs too).
SIZES = {"profile": 500, "candidates": 1000, "threads": 250, "replay": RewardModelConfig().replay_size}
QUICK_SIZES = {"profile": 40, "candidates": 80, "threads": 40, "replay": 32}
NEW_LABELS = 10  # RunConfig.retrain_every
TARGET_ROUND_S = 3.0  # "a round under a few seconds at 2,000 labels"
SEED = 0


# --------------------------------------------------------------------------- synthetic labels


def synthetic_labels(n: int, rng: np.random.Generator, thresholds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n segments (obs (n, T, 17), act (n, T, 6)) and ratings from HalfCheetah's reward form:
    r = obs[8] (forward velocity) - 0.1 |a|^2, summed over the segment, cut at ``thresholds``."""
    obs = rng.standard_normal((n, T, OBS_DIM)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, T, ACT_DIM)).astype(np.float32)
    returns = (obs[..., 8] - 0.1 * (act**2).sum(-1)).sum(-1)
    ratings = np.searchsorted(thresholds, returns).astype(np.int64)
    return obs, act, ratings


def rating_thresholds(rng: np.random.Generator) -> np.ndarray:
    """Class boundaries of the synthetic rule: quartiles of a large reference sample."""
    obs = rng.standard_normal((20_000, T))
    act = rng.uniform(-1, 1, (20_000, T, ACT_DIM))
    returns = (obs - 0.1 * (act**2).sum(-1)).sum(-1)
    return np.quantile(returns, np.linspace(0, 1, N_CLASSES + 1)[1:-1])


# --------------------------------------------------------------------------- inference


def make_env_step() -> tuple[Callable[[], object], np.ndarray]:
    """A raw HalfCheetah-v5 ``env.step`` with pre-drawn random actions (reset at episode end),
    and a real observation."""
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=SEED)
    env.action_space.seed(SEED)
    actions = np.stack([env.action_space.sample() for _ in range(1000)])
    state = {"i": 0}

    def step() -> None:
        i = state["i"] = (state["i"] + 1) % len(actions)
        _, _, terminated, truncated, _ = env.step(actions[i])
        if terminated or truncated:
            env.reset()

    return step, np.asarray(obs, dtype=np.float64)[None]


def inference_cases(ensemble: RewardEnsemble, obs: np.ndarray, act: np.ndarray) -> dict[str, Callable[[], object]]:
    """Reward functions as the VecEnv wrapper calls them: obs (1, 17) float64, act (1, 6) float32."""
    act_t = torch.as_tensor(act)

    def inference_mode() -> object:
        with torch.inference_mode():
            return ensemble.predict_reward(obs, act)

    def module_forward() -> object:
        with torch.no_grad():
            return ensemble(torch.as_tensor(obs, dtype=torch.float32), act_t).mean(dim=0).numpy()

    cases: dict[str, Callable[[], object]] = {
        "RewardEnsemble.predict_reward": lambda: ensemble.predict_reward(obs, act),
        "predict_reward in torch.inference_mode()": inference_mode,
        "module forward (ensemble(obs, act).mean(0))": module_forward,
    }
    snapshot = RewardSnapshot.from_ensemble(ensemble)
    cases["RewardSnapshot (the frozen copy the worker uses)"] = lambda: snapshot(obs, act)
    return cases


@dataclass
class PPOResult:
    name: str
    rollout: list[float]
    update: list[float]
    n_steps: int

    @property
    def rollout_us_per_step(self) -> float:
        return 1e6 * statistics.median(self.rollout) / self.n_steps

    @property
    def total_s(self) -> float:
        return statistics.median([r + u for r, u in zip(self.rollout, self.update)])

    @property
    def steps_per_s(self) -> float:
        return self.n_steps / self.total_s


def measure_ppo(
    reward_fns: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray] | None],
    *,
    n_steps: int,
    n_epochs: int,
    repeats: int,
) -> list[PPOResult]:
    """One rollout + update of SB3 PPO (the trainer's env stack and PPOConfig) per repeat and
    reward function, interleaved; None: PPO on the env's own reward (no wrapper)."""
    from stable_baselines3.common.callbacks import BaseCallback

    from run_settings.sections import PPOConfig
    from trainer.rl.envs import make_vec_env
    from trainer.rl.learned_reward import LearnedRewardVecEnv, RelabellingRolloutBuffer
    from trainer.rl.ppo import make_ppo
    from trainer.rl.recorder import SegmentRecorder

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.start = self.end = 0.0

        def _on_rollout_start(self) -> None:
            self.start = time.perf_counter()

        def _on_rollout_end(self) -> None:
            self.end = time.perf_counter()

        def _on_step(self) -> bool:
            return True

    ppo_cfg = dataclasses.replace(PPOConfig(), n_envs=1, n_steps=n_steps, n_epochs=n_epochs, batch_size=min(64, n_steps))
    models = {}
    for name, fn in reward_fns.items():
        venv = make_vec_env(ENV_ID, {}, seed=SEED)
        env = SegmentRecorder(venv, segment_steps=T, pool_size=500)
        if fn is None:
            models[name] = make_ppo(env, ppo_cfg, seed=SEED)
        else:
            reward_env = LearnedRewardVecEnv(env, fn)
            models[name] = make_ppo(reward_env, ppo_cfg, seed=SEED, rollout_buffer_class=RelabellingRolloutBuffer)
            reward_env.attach(models[name])  # r̂ of the rollout, in batches as it goes
    results = {name: PPOResult(name, [], [], n_steps) for name in reward_fns}
    for model in models.values():  # warm-up rollout + update
        model.learn(total_timesteps=n_steps, reset_num_timesteps=False)
    for _ in range(repeats):
        for name, model in models.items():
            clock = Clock()  # the rollout ends once r̂ is in: its time includes relabelling
            model.learn(total_timesteps=n_steps, callback=clock, reset_num_timesteps=False)
            t1 = time.perf_counter()
            results[name].rollout.append(clock.end - clock.start)
            results[name].update.append(t1 - clock.end)
    for model in models.values():
        model.get_env().close()
    return list(results.values())


# --------------------------------------------------------------------------- retraining


@dataclass
class RoundResult:
    n_labels: int
    first_s: float
    first_cpu_s: float
    first_epochs: int
    first_accuracy: float
    next_s: float
    next_cpu_s: float
    next_epochs: int
    next_accuracy: float
    all_s: float | None = None
    all_epochs: int | None = None
    all_accuracy: float | None = None

    @property
    def s_per_epoch(self) -> float:
        return self.first_s / self.first_epochs

    @property
    def ms_per_label_epoch(self) -> float:
        return 1000 * self.first_cpu_s / (self.first_epochs * self.n_labels)


def retraining_round(n: int, config: RewardModelConfig, thresholds: np.ndarray, *, seed: int = SEED) -> RoundResult:
    """A first round on n labels from fresh weights, then the next round with NEW_LABELS more
    (the ensemble and its optimisers carry on, and the new labels are marked new: what the
    worker does; with more labels than ``config.replay_size`` that round replays a sample).

    With replay in effect, a copy of the ensemble after the first round also does the next
    round the authors' way, every epoch over all labels ("all"), for comparison.
    """
    data_rng = np.random.default_rng(seed + n)
    obs, act, ratings = synthetic_labels(n + NEW_LABELS, data_rng, thresholds)
    ensemble = RewardEnsemble(OBS_DIM, ACT_DIM, config, seed=seed)
    rng = np.random.default_rng(seed)
    first, wall1, cpu1 = timed(lambda: ensemble.train_ratings(obs[:n], act[:n], ratings[:n], N_CLASSES, rng))
    every = None
    if config.replay_size is not None and n + NEW_LABELS > config.replay_size:
        state = ensemble.checkpoint_state()
        state["config"] = {**state["config"], "replay_size": None}
        every = RewardEnsemble.from_checkpoint_state(state)
    new = np.arange(n + NEW_LABELS) >= n
    nxt, wall2, cpu2 = timed(lambda: ensemble.train_ratings(obs, act, ratings, N_CLASSES, rng, new=new))
    result = RoundResult(
        n, wall1, cpu1, first.epochs, first.accuracy,  # type: ignore[attr-defined]
        wall2, cpu2, nxt.epochs, nxt.accuracy,  # type: ignore[attr-defined]
    )
    if every is not None:
        report, wall3, _ = timed(
            lambda: every.train_ratings(obs, act, ratings, N_CLASSES, np.random.default_rng(seed), new=new)
        )
        result.all_s = wall3
        result.all_epochs = report.epochs  # type: ignore[attr-defined]
        result.all_accuracy = report.accuracy  # type: ignore[attr-defined]
    return result


def profile_round(n: int, epochs: int, thresholds: np.ndarray, top: int = 12) -> tuple[list[list[str]], dict[str, float], float]:
    """cProfile of a ``train_ratings`` round (n labels, ``epochs`` epochs, fresh weights).

    Returns the top functions by own time (rows: function, own s, share), the cumulative share
    of a few named parts, and the total seconds.
    """
    rng = np.random.default_rng(SEED + 1)
    obs, act, ratings = synthetic_labels(n, rng, thresholds)
    ensemble = RewardEnsemble(OBS_DIM, ACT_DIM, dataclasses.replace(RewardModelConfig(), epochs=epochs), seed=SEED)
    train_rng = np.random.default_rng(SEED)
    profiler = cProfile.Profile()
    profiler.enable()
    ensemble.train_ratings(obs, act, ratings, N_CLASSES, train_rng)
    profiler.disable()
    stats = pstats.Stats(profiler, stream=io.StringIO())
    raw = stats.stats  # type: ignore[attr-defined]
    total = sum(v[2] for v in raw.values())  # own times add up to the profiled total
    rows = sorted(raw.items(), key=lambda kv: kv[1][2], reverse=True)[:top]
    table = [[_func_name(k), f"{v[2]:.2f}", f"{100 * v[2] / total:.0f}%"] for k, v in rows]

    def cumulative(*needles: str) -> float:
        best = 0.0
        for key, value in raw.items():
            name = _func_name(key)
            if any(needle in name for needle in needles):
                best = max(best, value[3])
        return best / total

    parts = {
        "backward (autograd engine)": cumulative("run_backward"),
        "forward of the members (_member_rewards)": cumulative("_member_rewards"),
        "Adam steps (Adam.step)": _adam_share(raw, total),
        "rating_loss (normalise, boundaries, cross-entropy)": cumulative("rating_loss"),
        "evaluation on all labels after the round (_eval_member_returns)": cumulative("_eval_member_returns"),
    }
    return table, parts, total


def _adam_share(raw: dict, total: float) -> float:
    return max((v[3] for k, v in raw.items() if k[2] == "step" and "adam" in k[0]), default=0.0) / total


def _func_name(key: tuple[str, int, str]) -> str:
    filename, line, name = key
    if filename == "~":
        return name
    parts = Path(filename).parts
    short = "/".join(parts[-2:]) if len(parts) > 1 else filename
    return f"{short}:{line}({name})"


# --------------------------------------------------------------------------- candidate fixes


def epoch_cases(n: int, thresholds: np.ndarray) -> dict[str, Callable[[], object]]:
    """One-epoch rounds at n labels: the default and candidates with less work per epoch."""
    rng = np.random.default_rng(SEED + 2)
    obs, act, ratings = synthetic_labels(n, rng, thresholds)
    one_epoch = dataclasses.replace(RewardModelConfig(), epochs=1)
    ensembles = {
        "default (3 members x 3x256, 1 thread)": RewardEnsemble(OBS_DIM, ACT_DIM, one_epoch, seed=SEED),
        "hidden_size=128": RewardEnsemble(OBS_DIM, ACT_DIM, dataclasses.replace(one_epoch, hidden_size=128), seed=SEED),
    }
    train_rng = np.random.default_rng(SEED)
    cases: dict[str, Callable[[], object]] = {
        name: (lambda e=e: e.train_ratings(obs, act, ratings, N_CLASSES, train_rng)) for name, e in ensembles.items()
    }
    # What train_ratings spends after its epochs: a no-grad pass over all labels for its report.
    default = next(iter(ensembles.values()))
    cases["its end-of-round evaluation alone (member_segment_returns, all labels)"] = (
        lambda: default.member_segment_returns(obs, act)
    )
    return cases


def measure_threads(n: int, thresholds: np.ndarray, *, repeats: int) -> tuple[Stats, Stats, int]:
    """One-epoch rounds at n labels with 1 and with all of the process's CPUs as torch threads,
    interleaved, unpinned (a second thread needs a second core)."""
    rng = np.random.default_rng(SEED + 3)
    obs, act, ratings = synthetic_labels(n, rng, thresholds)
    one_epoch = dataclasses.replace(RewardModelConfig(), epochs=1)
    ensemble = RewardEnsemble(OBS_DIM, ACT_DIM, one_epoch, seed=SEED)
    train_rng = np.random.default_rng(SEED)
    cores = len(os.sched_getaffinity(0))

    def with_threads(k: int) -> Callable[[], object]:
        def run() -> object:
            old = torch.get_num_threads()
            torch.set_num_threads(k)
            try:
                return ensemble.train_ratings(obs, act, ratings, N_CLASSES, train_rng)
            finally:
                torch.set_num_threads(old)

        return run

    stats = measure_interleaved({"1": with_threads(1), "n": with_threads(cores)}, repeats=repeats, warmup=1)
    return stats["1"], stats["n"], cores


# --------------------------------------------------------------------------- plot


def plot(rounds: list[RoundResult], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter, NullFormatter

    x = [r.n_labels for r in rounds]
    fig = Figure(figsize=(6.4, 3.8))
    ax = fig.add_subplot()
    ax.plot(x, [r.first_s for r in rounds], "o-", label="first round (fresh weights)")
    for r in rounds:
        ax.annotate(f"{r.first_epochs} ep", (r.n_labels, r.first_s), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.plot(x, [r.next_s for r in rounds], "s-", label=f"next round (+{NEW_LABELS} labels, warm)")
    for r in rounds:
        ax.annotate(f"{r.next_epochs} ep", (r.n_labels, r.next_s), textcoords="offset points", xytext=(4, -10), fontsize=7)
    ax.plot(x, [r.s_per_epoch for r in rounds], "^--", label="one epoch")
    ax.axhline(TARGET_ROUND_S, color="grey", linestyle=":", label=f"target {TARGET_ROUND_S:g} s")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels([str(v) for v in x])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("labels (segments of 30 steps)")
    ax.set_ylabel("seconds per round (wall, 1 core)")
    ax.set_title("Reward ensemble retraining, default RewardModelConfig", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, metadata={"Software": None})


# --------------------------------------------------------------------------- report


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.reward_model", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="smoke test: small sizes, few repeats")
    parser.add_argument("--write-docs", action="store_true", help=f"write the '## {SECTION}' section of --docs")
    parser.add_argument("--docs", type=Path, default=DOCS, help="markdown file to update (default docs/benchmarks.md)")
    parser.add_argument("--plot", type=Path, default=PLOT, help="where the retraining curve PNG goes")
    parser.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    parser.add_argument("--labels", type=int, nargs="+", help=f"label counts of the curve (default {' '.join(map(str, LABELS))})")
    args = parser.parse_args(argv)
    quick = args.quick
    route_mujoco_warnings()
    machine = Machine.now()
    thresholds = rating_thresholds(np.random.default_rng(SEED))
    labels = tuple(args.labels) if args.labels else (QUICK_LABELS if quick else LABELS)
    sizes = QUICK_SIZES if quick else SIZES

    with one_core(pin=not args.no_pin) as core:
        print(f"reward_model: {core.describe()}", flush=True)
        # 1. inference per step
        step, obs = make_env_step()
        act = np.random.default_rng(SEED).uniform(-1, 1, (1, ACT_DIM)).astype(np.float32)
        ensemble = RewardEnsemble(OBS_DIM, ACT_DIM, seed=SEED)
        cases = {"env.step (HalfCheetah-v5, raw)": step, **inference_cases(ensemble, obs, act)}
        number, repeats = (200, 3) if quick else (2000, 9)
        inference = measure_interleaved(cases, repeats=repeats, number=number, warmup=50)
        check_rows = np.random.default_rng(1).standard_normal((64, OBS_DIM))
        check_act = np.random.default_rng(2).uniform(-1, 1, (64, ACT_DIM)).astype(np.float32)
        snap = RewardSnapshot.from_ensemble(ensemble)
        max_diff = float(np.max(np.abs(snap(check_rows, check_act) - ensemble.predict_reward(check_rows, check_act))))
        # The rows of one background batch, as RelabellingRolloutBuffer evaluates them.
        batch_rows = CHUNK_STEPS
        batch_obs = np.random.default_rng(3).standard_normal((batch_rows, OBS_DIM))
        batch_act = np.random.default_rng(4).uniform(-1, 1, (batch_rows, ACT_DIM)).astype(np.float32)
        batch_snap = RewardSnapshot.from_ensemble(ensemble)
        batch_cases = {
            "predict_reward": lambda: ensemble.predict_reward(batch_obs, batch_act),
            "RewardSnapshot": lambda: batch_snap(batch_obs, batch_act),
        }
        batched = {
            name: (batch_rows, st)
            for name, st in measure_interleaved(batch_cases, repeats=repeats, number=5, warmup=1).items()
        }
        print("reward_model: inference done", flush=True)

        ppo_fns: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray] | None] = {
            "none (env reward, no wrapper)": None,
            "predict_reward": ensemble.predict_reward,
            "RewardSnapshot": RewardSnapshot.from_ensemble(ensemble),
        }
        ppo = measure_ppo(ppo_fns, n_steps=256 if quick else 2048, n_epochs=1 if quick else 10, repeats=1 if quick else 3)
        print("reward_model: PPO done", flush=True)

        # 2. retraining curve
        rounds = []
        for n in labels:
            rounds.append(retraining_round(n, dataclasses.replace(RewardModelConfig(), replay_size=sizes["replay"]), thresholds))
            r = rounds[-1]
            print(f"reward_model: {n} labels: first round {r.first_s:.1f} s ({r.first_epochs} epochs), "
                  f"next round {r.next_s:.1f} s ({r.next_epochs} epochs)", flush=True)

        # 3. profile and candidates
        prof_n = sizes["profile"]
        prof_table, prof_parts, prof_total = profile_round(prof_n, 1, thresholds)
        cand_n = sizes["candidates"]
        candidates = measure_interleaved(epoch_cases(cand_n, thresholds), repeats=1 if quick else 3, warmup=0)
        small = retraining_round(cand_n, dataclasses.replace(RewardModelConfig(), hidden_size=128), thresholds)
        print("reward_model: profile and candidates done", flush=True)
    one_thread, n_threads, cores = measure_threads(sizes["threads"], thresholds, repeats=1 if quick else 3)

    machine.finish()
    machine.extra["One core"] = core.describe() + "; the thread candidate runs unpinned"
    machine.extra["Versions"] = versions("torch", "numpy", "gymnasium", "mujoco", "stable_baselines3")
    plot(rounds, args.plot)

    text = report(
        machine=machine,
        command=command_line("benchmarks.reward_model", argv),
        quick=quick,
        inference=inference,
        batched=batched,
        number=number,
        max_diff=max_diff,
        ppo=ppo,
        rounds=rounds,
        prof=(prof_n, prof_table, prof_parts, prof_total),
        candidates=candidates,
        small=small,
        sizes=sizes,
        threads=(one_thread, n_threads, cores),
        plot_path=args.plot,
        docs_dir=args.docs.parent,
    )
    print()
    print(text)
    if args.write_docs:
        update_section(args.docs, SECTION, text)
        print(f"\nwrote '## {SECTION}' to {args.docs}")
    return 0


def report(
    *,
    machine: Machine,
    command: str,
    quick: bool,
    inference: dict[str, Stats],
    batched: dict[str, tuple[int, Stats]],
    number: int,
    max_diff: float,
    ppo: list[PPOResult],
    rounds: list[RoundResult],
    prof: tuple[int, list[list[str]], dict[str, float], float],
    candidates: dict[str, Stats],
    small: RoundResult,
    sizes: dict[str, int],
    threads: tuple[Stats, Stats, int],
    plot_path: Path,
    docs_dir: Path,
) -> str:
    names = list(inference)
    base = inference[names[0]]
    predict = inference[names[1]]
    inf_rows = [
        [
            name + (" (baseline)" if i == 0 else ""),
            f"{fmt(1e6 * s.median, 1)} ({fmt(1e6 * s.min, 1)})",
            fmt(1e6 * s.cpu_median, 1),
            f"{s.median / base.median:.2f}",
            f"{s.median / predict.median:.2f}",
        ]
        for i, (name, s) in enumerate(inference.items())
    ]
    none = ppo[0]
    ppo_rows = [
        [
            p.name,
            fmt(p.rollout_us_per_step),
            fmt(1e6 * (statistics.median(p.rollout) - statistics.median(none.rollout)) / p.n_steps),
            fmt(1000 * statistics.median(p.update)),
            fmt(p.steps_per_s),
            f"{p.steps_per_s / none.steps_per_s:.2f}",
        ]
        for p in ppo
    ]
    first100 = rounds[0]
    round_rows = [
        [
            str(r.n_labels),
            f"{r.first_s:.1f}",
            f"{r.first_cpu_s:.1f}",
            str(r.first_epochs),
            f"{r.s_per_epoch:.2f}",
            f"{r.ms_per_label_epoch:.2f}",
            f"{r.first_s / first100.first_s:.1f}",
            f"{r.first_accuracy:.2f}",
            f"{r.next_s:.1f}",
            f"{r.next_cpu_s:.1f}",
            str(r.next_epochs),
            f"{r.next_accuracy:.2f}",
            f"{r.next_cpu_s / TARGET_ROUND_S:.1f}",
        ]
        for r in rounds
    ]
    prof_n, prof_table, prof_parts, prof_total = prof
    one, many, cores = threads
    cand_names = list(candidates)
    cand_base = candidates[cand_names[0]]
    biggest = rounds[-1]
    try:
        plot_link = os.path.relpath(plot_path, docs_dir)
    except ValueError:
        plot_link = str(plot_path)
    lines = [
        f"Command: `{command}`" + (" (quick mode: a smoke test, not figures to cite)" if quick else ""),
        "",
        f"Run {machine.started:%Y-%m-%d %H:%M %Z}.",
        "",
        *machine.lines(),
        "",
        "### Inference per env step",
        "",
        (f"One (1, {OBS_DIM}) float64 observation and (1, {ACT_DIM}) float32 action per call, as a "
        "per-step reward wrapper would pass them (the worker instead relabels its rollouts in batches "
        f"of {CHUNK_STEPS} steps on a background thread, `RelabellingRolloutBuffer`: the batch rows "
        "below); fresh default ensemble (3 members x 3x256). "
        f"Interleaved with the baseline, {base.n} samples of {number} calls each; µs per call, median (min)."),
        "",
        md_table(["per step", "µs median (min)", "CPU µs", "vs env.step", "vs predict_reward"], inf_rows),
        "",
        (f"- predict_reward costs **{predict.median / base.median:.1f}x one raw env.step** "
        f"({fmt(1e6 * predict.median)} µs vs {fmt(1e6 * base.median)} µs)."),
    ]
    snap = inference[names[-1]]
    lines.append(
        f"- RewardSnapshot: {fmt(1e6 * snap.median)} µs, {predict.median / snap.median:.1f}x faster than "
        f"predict_reward, {snap.median / base.median:.1f}x an env.step; max |difference| to "
        f"predict_reward on 64 random rows: {max_diff:.1e}."
    )
    for name, (rows, st) in batched.items():
        lines.append(
            f"- {name} on a batch of {rows} rows (one background batch): {fmt(1e6 * st.median / rows, 1)} µs "
            f"per row, {st.median / rows / base.median:.2f}x an env.step."
        )
    lines += [
        "",
        (f"In context: SB3 PPO with the trainer's PPOConfig (n_steps {ppo[0].n_steps}, one env, "
        "`make_vec_env` + `SegmentRecorder` + `LearnedRewardVecEnv`), one rollout + update per "
        "sample, interleaved, median. \"extra µs/step\" is the rollout time per step above the "
        "no-reward-model baseline. Pinned to one core like the rest of this section, the background "
        "r̂ thread shares the learner's core here; \"Trainer throughput\" measures the loop unpinned."),
        "",
        md_table(["reward function", "rollout µs/step", "extra µs/step", "update ms", "env steps/s", "vs none"], ppo_rows),
        "",
        "### Retraining time vs labels",
        "",
        (f"`train_ratings` with the default RewardModelConfig ({_config_repr(RewardModelConfig())}); "
        f"segments of T={T}, obs {OBS_DIM}, act {ACT_DIM}, {N_CLASSES} classes; synthetic rule: "
        "per-step reward obs[8] - 0.1 |a|^2 (HalfCheetah's form) summed, cut at fixed quartiles. "
        "\"first\": fresh weights (one measurement; s/epoch averages its epochs). \"next\": the "
        f"round after it with {NEW_LABELS} more labels, same ensemble and optimisers (what the "
        "worker does every `retrain_every` labels). Wall seconds unless CPU."),
        "",
        md_table(
            ["labels", "first s", "first CPU s", "epochs", "s/epoch", "CPU ms per label-epoch", f"vs {first100.n_labels} labels",
             "accuracy", "next s", "next CPU s", "next epochs", "next accuracy",
             f"next CPU / {TARGET_ROUND_S:g} s target"],
            round_rows,
        ),
        "",
        f"![retraining time vs labels]({plot_link})",
        "",
        (f"- At {biggest.n_labels} labels a first round takes **{biggest.first_s:.0f} s** and the next "
        f"round **{biggest.next_s:.1f} s** ({biggest.next_cpu_s:.1f} s CPU, {biggest.next_epochs} epochs) against a "
        f"target of {TARGET_ROUND_S:g} s ({biggest.next_cpu_s / TARGET_ROUND_S:.1f}x the target on CPU time). Cost is linear in labels x epochs: "
        f"{biggest.ms_per_label_epoch:.2f} ms CPU per label-epoch at {biggest.n_labels} labels, "
        f"{first100.ms_per_label_epoch:.2f} at {first100.n_labels}."),
        "",
        "### Where a round's time goes (cProfile)",
        "",
        (f"A fresh one-epoch round on {prof_n} labels, "
        f"{prof_total:.1f} s under the profiler. Cumulative shares:"),
        "",
        md_table(["part", "share of the round"], [[k, f"{100 * v:.0f}%"] for k, v in prof_parts.items()]),
        "",
        "Top functions by own time:",
        "",
        md_table(["function", "own s", "share"], prof_table),
        "",
        "### Candidate fixes (measured, not applied)",
        "",
        (f"One-epoch rounds at {sizes['candidates']} labels, interleaved with the default; the thread "
        f"candidate at {sizes['threads']} labels, unpinned, interleaved with one thread (also unpinned):"),
        "",
        md_table(
            ["variant", "s median (min)", "vs baseline"],
            [[name, f"{s.median:.2f} ({s.min:.2f})", f"{s.median / cand_base.median:.2f}"] for name, s in candidates.items()]
            + [[f"torch threads = {cores} during the round (baseline: 1 thread, {one.median:.2f} s)",
                f"{many.median:.2f} ({many.min:.2f})", f"{many.median / one.median:.2f}"]],
        ),
        "",
    ]
    same = next((r for r in rounds if r.n_labels == small.n_labels), None)
    whole = [["hidden_size=128", small]] + ([["default", same]] if same is not None else [])
    lines += [
        (f"Whole rounds at {small.n_labels} labels with hidden_size=128 (first, then next with "
        f"+{NEW_LABELS}), beside the default's from the curve:"),
        "",
        md_table(
            ["config", "first s", "epochs", "accuracy", "next s", "next epochs", "next accuracy"],
            [[name, f"{r.first_s:.1f}", str(r.first_epochs), f"{r.first_accuracy:.2f}", f"{r.next_s:.1f}",
              str(r.next_epochs), f"{r.next_accuracy:.2f}"] for name, r in reversed(whole)],
        ),
        "",
    ]
    compared = [r for r in rounds if r.all_s is not None]
    if compared:
        lines += [
            "### Replay (applied: the default)",
            "",
            (f"Replay (`replay_size={sizes['replay']}`): a next round trains each epoch on "
            f"the {NEW_LABELS} new labels plus a fresh random sample of the old ones, "
            f"{sizes['replay']} in all, instead of on all labels (the authors' way, "
            "`replay_size=None`); same ensemble after the first round, accuracy on all labels:"),
            "",
            md_table(
                ["labels", "next s (replay)", "epochs", "accuracy", "next s (all labels)", "epochs", "accuracy",
                 "replay vs all"],
                [[str(r.n_labels + NEW_LABELS), f"{r.next_s:.1f}", str(r.next_epochs), f"{r.next_accuracy:.2f}",
                  f"{r.all_s:.1f}", str(r.all_epochs), f"{r.all_accuracy:.2f}", f"{r.next_s / r.all_s:.2f}"]
                 for r in compared],
            ),
        ]
    return "\n".join(lines)


def _config_repr(cfg: RewardModelConfig) -> str:
    return ", ".join(f"{f.name}={getattr(cfg, f.name)!r}" for f in dataclasses.fields(cfg))


if __name__ == "__main__":
    raise SystemExit(main())
