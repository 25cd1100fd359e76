"""Measure the synthetic rating teacher's per-step reward range [lo, hi] of an environment.

lo is a low percentile of the per-step mean true reward over segments of a uniformly random
policy; hi is a high percentile over segments of a PPO policy trained on the true reward: for a
bounded number of steps here, or (`--expert`) the policy a learning-benchmark true-reward run
saved, so that the classes span what good behaviour earns at the benchmark's size. The numbers in `research.teachers.DEFAULT_RANGES` come from this
script; docs/teachers.md gives the command, the machine and the table.

    python -m research.teacher_ranges --env HalfCheetah-v5 --ppo-steps 150000

Segments are cut as the trainer cuts them: non-overlapping windows of `--segment-steps` steps
inside one episode. Random Hopper and Walker2d episodes mostly end (fall) within 50 steps, so
an episode's last stretch is kept too when it has at least `--min-steps` steps; its per-step
mean is what a teacher would rate, scaled to any length.
"""

from __future__ import annotations

import trainer  # noqa: F401  (sets MUJOCO_GL before mujoco loads)

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from app.environments import make_env
from trainer.rl.envs import route_mujoco_warnings

DEFAULT_ENVS = ("HalfCheetah-v5", "Walker2d-v5", "Hopper-v5", "Swimmer-v5", "Ant-v5")

Policy = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class RangeMeasurement:
    """What one measurement found; lo and hi are mean true reward per step."""

    env_id: str
    env_kwargs: dict[str, Any]
    segment_steps: int
    min_steps: int
    lo_percentile: float
    hi_percentile: float
    lo: float
    hi: float
    ppo_steps: int
    seed: int
    random_segments: int
    trained_segments: int
    # Percentiles 5/25/50/75/95 of the per-step segment means, for the record.
    random_quantiles: list[float] = field(default_factory=list)
    trained_quantiles: list[float] = field(default_factory=list)
    random_episode_return: float = float("nan")
    trained_episode_return: float = float("nan")
    train_seconds: float = float("nan")


def segment_means(episodes: list[tuple[np.ndarray, bool]], segment_steps: int, min_steps: int) -> np.ndarray:
    """Per-step mean reward of each segment cut from episodes.

    Args:
        episodes: (rewards (T,), ended) per episode; `ended` is True when the episode ended
            (terminated or truncated) and False when the collection budget cut it off.
        segment_steps: k, the window length.
        min_steps: an ended episode's last stretch shorter than k is kept when it has at least
            this many steps (set min_steps > k to drop such stretches).
    Returns:
        (S,) mean reward per step of each segment, in episode order.
    """
    means: list[float] = []
    for rewards, ended in episodes:
        n_full = len(rewards) // segment_steps
        for j in range(n_full):
            means.append(float(np.mean(rewards[j * segment_steps : (j + 1) * segment_steps])))
        tail = rewards[n_full * segment_steps :]
        if ended and len(tail) >= min_steps and len(tail) > 0:
            means.append(float(np.mean(tail)))
    return np.asarray(means, dtype=np.float64)


def collect_episodes(
    env: gym.Env, policy: Policy, *, n_steps: int, seed: int
) -> list[tuple[np.ndarray, bool]]:
    """Roll `policy` for `n_steps` env steps; per-episode true rewards and whether each ended."""
    episodes: list[tuple[np.ndarray, bool]] = []
    obs, _ = env.reset(seed=seed)
    rewards: list[float] = []
    for _ in range(n_steps):
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
        rewards.append(float(reward))
        if terminated or truncated:
            episodes.append((np.asarray(rewards), True))
            rewards = []
            obs, _ = env.reset()
    if rewards:
        episodes.append((np.asarray(rewards), False))
    return episodes


def _episode_return(episodes: list[tuple[np.ndarray, bool]]) -> float:
    ended = [float(r.sum()) for r, done in episodes if done]
    return float(np.mean(ended)) if ended else float("nan")


def train_ppo(env_id: str, env_kwargs: dict[str, Any], *, steps: int, seed: int) -> Any:
    """stable-baselines3 PPO with its defaults, on the env's true reward, one env, CPU."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor

    from trainer.rl.ppo import without_log_folder

    env = Monitor(make_env(env_id, env_kwargs))
    env.reset(seed=seed)
    model = without_log_folder(PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0))
    model.learn(total_timesteps=steps)
    return model


def load_expert(run_dir: Path, env_id: str, env_kwargs: dict[str, Any]) -> Policy:
    """The policy a learning-benchmark true-reward run saved in `run_dir` (research.synthetic's
    `policy_folder`): its PPO and, where it normalised observations, their statistics, frozen."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from research.synthetic import policy_folder

    folder = policy_folder(run_dir)
    model = PPO.load(folder / "ppo.zip", device="cpu")
    stats = folder / "vecnormalize.pkl"
    normalize: VecNormalize | None = None
    if stats.exists():
        normalize = VecNormalize.load(str(stats), DummyVecEnv([lambda: make_env(env_id, env_kwargs)]))
        normalize.training = False

    def policy(obs: np.ndarray) -> np.ndarray:
        seen = normalize.normalize_obs(obs) if normalize is not None else obs
        return model.predict(seen, deterministic=False)[0]

    policy.steps = int(model.num_timesteps)  # type: ignore[attr-defined]
    return policy


def measure(
    env_id: str,
    *,
    env_kwargs: dict[str, Any] | None = None,
    ppo_steps: int,
    expert: Path | None = None,
    eval_steps: int = 10_000,
    segment_steps: int = 50,
    min_steps: int = 10,
    lo_percentile: float = 5.0,
    hi_percentile: float = 95.0,
    seed: int = 0,
) -> RangeMeasurement:
    """Measure [lo, hi] for one env (see the module docstring)."""
    env_kwargs = dict(env_kwargs or {})
    quantile_levels = [5, 25, 50, 75, 95]

    env = make_env(env_id, env_kwargs)
    env.action_space.seed(seed)
    random_episodes = collect_episodes(env, lambda _obs: env.action_space.sample(), n_steps=eval_steps, seed=seed)
    random_means = segment_means(random_episodes, segment_steps, min_steps)

    start = time.monotonic()
    if expert is not None:
        trained: Policy = load_expert(expert, env_id, env_kwargs)
        ppo_steps = trained.steps  # type: ignore[attr-defined]
    else:
        model = train_ppo(env_id, env_kwargs, steps=ppo_steps, seed=seed)

        def trained(obs: np.ndarray) -> np.ndarray:
            return model.predict(obs, deterministic=False)[0]

    train_seconds = time.monotonic() - start
    # Stochastic actions, as the training rollouts the teacher rates are sampled.
    trained_episodes = collect_episodes(env, trained, n_steps=eval_steps, seed=seed + 1)
    trained_means = segment_means(trained_episodes, segment_steps, min_steps)
    env.close()

    return RangeMeasurement(
        env_id=env_id,
        env_kwargs=env_kwargs,
        segment_steps=segment_steps,
        min_steps=min_steps,
        lo_percentile=lo_percentile,
        hi_percentile=hi_percentile,
        lo=float(np.percentile(random_means, lo_percentile)),
        hi=float(np.percentile(trained_means, hi_percentile)),
        ppo_steps=ppo_steps,
        seed=seed,
        random_segments=int(random_means.size),
        trained_segments=int(trained_means.size),
        random_quantiles=[float(q) for q in np.percentile(random_means, quantile_levels)],
        trained_quantiles=[float(q) for q in np.percentile(trained_means, quantile_levels)],
        random_episode_return=_episode_return(random_episodes),
        trained_episode_return=_episode_return(trained_episodes),
        train_seconds=train_seconds,
    )


def _fmt(values: list[float]) -> str:
    return " / ".join(f"{v:.3f}" for v in values)


def markdown_table(results: list[RangeMeasurement]) -> str:
    lines = [
        "| env | lo | hi | random p5/25/50/75/95 (segments) | PPO p5/25/50/75/95 (segments) "
        "| random ep. return | PPO ep. return | PPO steps | train s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m in results:
        lines.append(
            f"| {m.env_id} | {m.lo:.3f} | {m.hi:.3f} | {_fmt(m.random_quantiles)} ({m.random_segments}) "
            f"| {_fmt(m.trained_quantiles)} ({m.trained_segments}) | {m.random_episode_return:.1f} "
            f"| {m.trained_episode_return:.1f} | {m.ppo_steps} | {m.train_seconds:.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", action="append", help=f"env id, repeatable (default: {', '.join(DEFAULT_ENVS)})")
    parser.add_argument("--env-kwargs", default="{}", help="JSON kwargs for gym.make, e.g. '{\"terminate_when_unhealthy\": false}'")
    parser.add_argument("--ppo-steps", type=int, default=150_000)
    parser.add_argument(
        "--expert", type=Path,
        help="a learning-benchmark true-reward run folder (its run.db, or ppo.zip and vecnormalize.pkl): rate against what it earns "
        "instead of training PPO here",
    )
    parser.add_argument("--eval-steps", type=int, default=10_000, help="env steps per policy to cut segments from")
    parser.add_argument("--segment-steps", type=int, default=50)
    parser.add_argument("--min-steps", type=int, default=10, help="shortest episode tail kept as a segment")
    parser.add_argument("--lo-percentile", type=float, default=5.0)
    parser.add_argument("--hi-percentile", type=float, default=95.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--json-out", help="append one JSON line per env to this file")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    route_mujoco_warnings()

    results = []
    for env_id in args.env or DEFAULT_ENVS:
        m = measure(
            env_id,
            env_kwargs=json.loads(args.env_kwargs),
            ppo_steps=args.ppo_steps,
            expert=args.expert,
            eval_steps=args.eval_steps,
            segment_steps=args.segment_steps,
            min_steps=args.min_steps,
            lo_percentile=args.lo_percentile,
            hi_percentile=args.hi_percentile,
            seed=args.seed,
        )
        results.append(m)
        print(json.dumps(asdict(m)), flush=True)
        if args.json_out:
            with open(args.json_out, "a") as f:
                f.write(json.dumps(asdict(m)) + "\n")

    print(markdown_table(results))
    print("DEFAULT_RANGES = {")
    for m in results:
        print(f'    "{m.env_id}": RatingRange(lo={m.lo:.3f}, hi={m.hi:.3f}),')
    print("}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
