"""`RunConfig`, everything one trainer run needs to know: its sections (run_settings.sections) and
its own numbers, built from an experiment's database row and its `trainer_config` JSON."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from run_settings.sections import (
    Bounds,
    PPOConfig,
    RenderConfig,
    RewardModelConfig,
    build_section,
    check_bounds,
    ppo_config,
)

QUERY_SELECTIONS = ("disagreement", "entropy", "uniform", "balanced")
LEARNED_REWARD, ENV_REWARD = "learned", "env"
REWARD_SOURCES = (LEARNED_REWARD, ENV_REWARD)


@dataclass(frozen=True)
class RunConfig:
    """Everything one trainer run needs to know."""

    env_id: str
    env_kwargs: dict[str, Any]
    feedback_kind: str
    """"rating" or "preference": the run's condition."""
    n_classes: int | None
    """Rating classes; None for preference runs."""
    segment_steps: int
    """Steps per segment: from the experiment's seconds ÷ env dt, or given directly."""
    total_steps: int
    """PPO keeps learning after people stop, until this many env steps."""
    reward_source: str = LEARNED_REWARD
    """What PPO learns from: "learned", the reward model its labels train (every study's run), or
    "env", the env's own reward with nothing asked or trained (the ceiling a benchmark measures
    the learned runs against, research/synthetic.py)."""
    queue_size: int = 10
    """Unlabelled queries kept ready per run, so a participant never waits."""
    retrain_every: int = 10
    """Retrain the reward model after this many new labels."""
    retrain_idle_s: float = 30.0
    """...or once the newest untrained label is this old, so a few last labels still count."""
    retrain_blocking: bool = False
    """Wait for each retraining before the next rollout, instead of training in the background
    while PPO goes on: for benchmarks, so that results do not depend on the machine's speed."""
    pool_size: int = 500
    """Newest candidate segments kept in memory for query selection."""
    query_selection: str = "disagreement"
    """"disagreement" (std over members), "entropy" (of the mean predicted class or preference
    distribution) or "uniform"."""
    candidates_multiple: int = 5
    """Disagreement is ranked over up to this many × the queries needed."""
    unsupervised_steps: int = 0
    """Env steps at the start in which PPO learns from a state-entropy reward instead of the
    reward model's, to explore before labels shape it (BPref's unsupervised pre-training,
    trainer.rl.exploration); labels given meanwhile train the reward model, which takes over at
    the first rollout end past these steps. 0: none."""
    seed: int = 0
    checkpoint_dir: Path = Path("./data/checkpoints")
    checkpoint_every: int = 102_400
    """Env steps between checkpoints when no retraining makes one (so a long run resumes near
    where it stopped)."""
    final_video_seconds: float = 10.0
    """Length of the finished policy's video on the researcher's run page."""
    lease_s: float = 120.0
    """A run whose worker has not renewed its lease for this long may be claimed by another."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    reward: RewardModelConfig = field(default_factory=RewardModelConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        check_bounds(self, RUN_BOUNDS, above_zero=("final_video_seconds", "lease_s"))
        if self.reward_source not in REWARD_SOURCES:
            raise ValueError(f"reward_source must be one of {REWARD_SOURCES}, got {self.reward_source!r}")


# RunConfig's own numbers a trainer_config may set; the experiment's fields have the form's bounds.
RUN_BOUNDS: Bounds = {
    "retrain_idle_s": (0.0, 1e9), "pool_size": (1, 100_000), "candidates_multiple": (1, 1_000),
    "unsupervised_steps": (0, 10**12),
    "seed": (0, 2**32 - 1), "checkpoint_every": (1, 10**12), "final_video_seconds": (0.0, 600.0),
    "lease_s": (0.0, 86_400.0),
}  # fmt: skip


def run_config_from_experiment(
    experiment: Any, run: Any, *, segment_steps: int, data_dir: Path
) -> RunConfig:
    """Combine an experiment row, its run and its `trainer_config` JSON into a RunConfig.

    `trainer_config` may hold `ppo` (a `preset` name plus PPOConfig fields; the env's zoo preset
    by default), `reward` and `render` sections and top-level RunConfig fields (e.g.
    `pool_size`); anything it does not name keeps its default.
    """
    extra = dict(experiment.trainer_config or {})
    ppo = ppo_config(experiment.env_id, extra.pop("ppo", {}))
    reward = build_section(RewardModelConfig, extra.pop("reward", {}))
    render = build_section(RenderConfig, extra.pop("render", {}))
    if experiment.query_selection not in QUERY_SELECTIONS:
        raise ValueError(f"unknown query selection {experiment.query_selection!r}; use one of {QUERY_SELECTIONS}")
    base = dict(
        env_id=experiment.env_id,
        env_kwargs=dict(experiment.env_kwargs or {}),
        feedback_kind=run.feedback_kind,
        n_classes=run.n_classes,
        query_selection=experiment.query_selection,
        segment_steps=segment_steps,
        total_steps=run.total_steps,
        queue_size=experiment.queue_size,
        retrain_every=experiment.retrain_every,
        seed=run.seed,
        checkpoint_dir=data_dir / "checkpoints" / f"run-{run.id}",
        ppo=ppo,
        reward=reward,
        render=render,
    )
    unknown = set(extra) - {f.name for f in dataclasses.fields(RunConfig)}
    if unknown:
        raise ValueError(f"unknown trainer settings: {sorted(unknown)}")
    return RunConfig(**{**base, **extra})
