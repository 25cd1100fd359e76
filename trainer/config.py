"""Trainer configuration: one dataclass per part, built from an experiment's database row."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from trainer.rl.render import RenderConfig
from trainer.rl.reward_model import RewardModelConfig

T = TypeVar("T")
QUERY_SELECTIONS = ("disagreement", "entropy", "uniform")


@dataclass(frozen=True)
class PPOConfig:
    """stable-baselines3 PPO hyperparameters (its MuJoCo defaults)."""

    n_steps: int = 2048
    """Env steps per rollout; reward weights are swapped and clips queued between rollouts."""
    batch_size: int = 64
    n_epochs: int = 10
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    device: str = "cpu"
    """The MLP policy is small: the CPU is faster than a GPU round trip."""
    torch_threads: int = 1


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
    queue_size: int = 10
    """Unlabelled queries kept ready per run, so a participant never waits."""
    retrain_every: int = 10
    """Retrain the reward model after this many new labels."""
    retrain_idle_s: float = 30.0
    """...or once the newest untrained label is this old, so a few last labels still count."""
    pool_size: int = 500
    """Newest candidate segments kept in memory for query selection."""
    query_selection: str = "disagreement"
    """"disagreement" (std over members), "entropy" (of the mean predicted class or preference
    distribution) or "uniform"."""
    candidates_multiple: int = 5
    """Disagreement is ranked over up to this many × the queries needed."""
    seed: int = 0
    checkpoint_dir: Path = Path("./data/checkpoints")
    final_video_seconds: float = 10.0
    """Length of the finished policy's video on the researcher's run page."""
    lease_s: float = 120.0
    """A run whose worker has not renewed its lease for this long may be claimed by another."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    reward: RewardModelConfig = field(default_factory=RewardModelConfig)
    render: RenderConfig = field(default_factory=RenderConfig)


def _build(cls: type[T], overrides: dict[str, Any]) -> T:
    """A frozen config dataclass from defaults plus overrides; unknown keys are an error."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(overrides) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} settings: {sorted(unknown)}")
    return cls(**overrides)


def run_config_from_experiment(
    experiment: Any, run: Any, *, segment_steps: int, data_dir: Path
) -> RunConfig:
    """Combine an experiment row, its run and its `trainer_config` JSON into a RunConfig.

    `trainer_config` may hold `ppo`, `reward` and `render` sections and top-level RunConfig
    fields (e.g. `pool_size`); anything it does not name keeps its default.
    """
    extra = dict(experiment.trainer_config or {})
    ppo = _build(PPOConfig, extra.pop("ppo", {}))
    reward = _build(RewardModelConfig, extra.pop("reward", {}))
    render = _build(RenderConfig, extra.pop("render", {}))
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
