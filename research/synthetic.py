"""Synthetic feedback experiments: PPO on a learned reward, labelled in-process by an oracle.

The in-process sibling of the worker's `FeedbackLoop` (trainer/worker.py), without database,
clips or people: between PPO rollouts, once the schedule says so, it

  1. picks queries from the SegmentRecorder's pool by ensemble disagreement (or uniformly):
     single segments for ratings, disjoint random pairs ranked by preference disagreement
     for preferences;
  2. labels them with a synthetic teacher (research.teachers) from each segment's true return;
  3. retrains the reward ensemble on all labels so far and swaps a RewardSnapshot of it
     into the learner's LearnedRewardVecEnv.

A "true-reward" run is plain PPO on the env's own reward with the same hyperparameters: the
ceiling the learned-reward runs are measured against. Every run records, per rollout, the
ground-truth episode return (Monitor sits under the reward swap, so it is the env's own).

    result = run_synthetic(SyntheticConfig("HalfCheetah-v5", feedback="rating", n_classes=4),
                           np.random.default_rng(0))
"""

from __future__ import annotations

import trainer  # noqa: F401  (sets MUJOCO_GL before anything loads mujoco)

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv

from trainer.config import PPOConfig
from trainer.rl.envs import make_vec_env, obs_act_dims, route_mujoco_warnings
from trainer.rl.learned_reward import LearnedRewardVecEnv, RelabellingRolloutBuffer, RewardSnapshot
from trainer.rl.ppo import make_ppo
from trainer.rl.reward_model import RewardEnsemble, RewardModelConfig, TrainReport
from trainer.rl.segments import SegmentData, SegmentRecorder, stack_segments
from trainer.rl.selection import preference_disagreement, rating_disagreement, select_top, select_uniform
from research.teachers import (
    DEFAULT_RANGES,
    PreferenceNoise,
    PreferenceTeacher,
    RatingNoise,
    RatingRange,
    RatingTeacher,
)

FEEDBACK_KINDS = ("rating", "preference", "true-reward")
QUERY_SELECTIONS = ("disagreement", "uniform")


@dataclass(frozen=True)
class SyntheticConfig:
    """One synthetic experiment run: env, feedback kind, label budget and schedule, learner."""

    env_id: str
    feedback: str = "rating"
    """"rating" (RbRL), "preference" (PbRL) or "true-reward" (PPO on the env's reward: the ceiling)."""
    n_classes: int | None = None
    """Rating classes n; required for "rating", ignored otherwise."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    segment_steps: int = 50
    """Steps per queried segment (the paper's 50)."""
    total_steps: int = 100_000
    """PPO env steps of the run."""
    label_budget: int = 400
    """Total queries the teacher is asked over the run; a preference query (one pair) counts as one."""
    labels_per_round: int = 50
    """Queries due at each feedback round; a round short of candidates leaves the rest due later."""
    first_feedback_steps: int = 2048
    """The first feedback round is at the first rollout end at or after this many env steps."""
    feedback_every: int = 10_000
    """Later rounds follow at the first rollout end at least this many env steps after the last."""
    query_selection: str = "disagreement"
    """"disagreement" (ensemble std) or "uniform"."""
    candidates_multiple: int = 5
    """Disagreement is ranked over up to this many × the queries needed (newest segments first)."""
    pool_size: int = 2000
    """Newest unqueried segments kept as candidates."""
    n_envs: int = 1
    """Parallel env copies stepped together (DummyVecEnv, one process). A rollout stays
    `ppo.n_steps` env steps in all: `ppo.n_steps // n_envs` steps of each copy."""
    seed: int = 0
    """Seeds the env, PPO and the reward ensemble's initial weights."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    reward: RewardModelConfig = field(default_factory=RewardModelConfig)
    rating_range: RatingRange | None = None
    """The rating teacher's per-step range; None takes research.teachers.DEFAULT_RANGES[env_id]."""
    rating_noise: RatingNoise = field(default_factory=RatingNoise)
    preference_noise: PreferenceNoise = field(default_factory=PreferenceNoise)

    def __post_init__(self) -> None:
        if self.feedback not in FEEDBACK_KINDS:
            raise ValueError(f"feedback must be one of {FEEDBACK_KINDS}, got {self.feedback!r}")
        if self.feedback == "rating" and (self.n_classes is None or self.n_classes < 2):
            raise ValueError(f"rating feedback needs n_classes >= 2, got {self.n_classes}")
        if self.query_selection not in QUERY_SELECTIONS:
            raise ValueError(f"query_selection must be one of {QUERY_SELECTIONS}, got {self.query_selection!r}")
        if self.label_budget < 0 or self.labels_per_round < 1 or self.candidates_multiple < 1:
            raise ValueError("need label_budget >= 0, labels_per_round >= 1 and candidates_multiple >= 1")
        if self.segment_steps < 1 or self.total_steps < 1 or self.feedback_every < 1:
            raise ValueError("segment_steps, total_steps and feedback_every must be positive")
        if self.n_envs < 1 or self.ppo.n_steps % self.n_envs:
            raise ValueError(f"n_envs must be positive and divide ppo.n_steps ({self.ppo.n_steps}), got {self.n_envs}")

    @property
    def condition(self) -> str:
        """A short name: "rating-n4", "preference" or "true-reward"."""
        return f"rating-n{self.n_classes}" if self.feedback == "rating" else self.feedback

    def teacher_range(self) -> RatingRange:
        if self.rating_range is not None:
            return self.rating_range
        try:
            return DEFAULT_RANGES[self.env_id]
        except KeyError:
            raise ValueError(f"no default rating range for {self.env_id}: pass rating_range") from None


@dataclass(frozen=True)
class RolloutRow:
    """Progress at the end of one PPO rollout (after that rollout's feedback round, if any)."""

    env_steps: int
    true_return: float
    """Mean ground-truth return of the episodes that ended during this rollout; NaN if none did."""
    episodes: int
    """How many episodes ended during this rollout."""
    true_return_last100: float
    """SB3's own smoothing: mean over its ep_info_buffer (the last ≤ 100 episodes)."""
    labels_used: int
    """Labels answered so far (skips excluded); the reward model trains on all of them."""
    queries_asked: int
    """Queries put to the teacher so far; bounded by the label budget."""
    reward_accuracy: float
    """Training-label accuracy of the ensemble mean after the latest retraining; NaN before."""
    reward_spearman: float
    """Spearman correlation of predicted vs true segment returns over the unlabelled pool after
    the latest retraining (held out: none of them was a label); NaN before."""
    wall_s: float
    """Seconds since the run started."""


@dataclass(frozen=True)
class FeedbackRound:
    """One round of queries, labels and reward-model retraining."""

    env_steps: int
    queries: int
    labels: int
    """Answered in this round (queries minus skips)."""
    labels_total: int
    report: TrainReport | None
    reward_spearman: float
    class_counts: tuple[int, ...]
    """Ratings: how many of all labels so far are in each class. Preferences: (a, b, equal)."""
    train_s: float
    """Seconds the round took: selection, labels, retraining and the Spearman check."""


@dataclass
class SyntheticResult:
    config: SyntheticConfig
    rows: list[RolloutRow]
    rounds: list[FeedbackRound]
    wall_s: float
    model: PPO | None = field(default=None, repr=False, compare=False)
    """The trained learner (its rollout_buffer holds the last rollout), dropped when pickled."""
    ensemble: RewardEnsemble | None = field(default=None, repr=False, compare=False)
    snapshot: RewardSnapshot | None = field(default=None, repr=False, compare=False)
    """The reward the learner saw during its last rollout."""

    @property
    def labels_used(self) -> int:
        return self.rows[-1].labels_used if self.rows else 0

    @property
    def queries_asked(self) -> int:
        return self.rows[-1].queries_asked if self.rows else 0

    def without_models(self) -> SyntheticResult:
        """A copy with only plain data, cheap to send between processes."""
        return SyntheticResult(self.config, self.rows, self.rounds, self.wall_s)


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (ties get their average rank); NaN for < 2 points or no spread."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"need two (N,) arrays, got {x.shape} and {y.shape}")
    if x.size < 2:
        return float("nan")
    rx, ry = _average_ranks(x), _average_ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denominator = math.sqrt(float((rx**2).sum() * (ry**2).sum()))
    return float((rx * ry).sum() / denominator) if denominator > 0 else float("nan")


def _average_ranks(a: np.ndarray) -> np.ndarray:
    order = np.argsort(a, kind="stable")
    ranks = np.empty(a.size)
    ranks[order] = np.arange(a.size, dtype=np.float64)
    _, inverse, counts = np.unique(a, return_inverse=True, return_counts=True)
    return (np.bincount(inverse, weights=ranks) / counts)[inverse]


class _Labels:
    """Every label of the run so far, as the arrays the ensemble trains on."""

    def __init__(self) -> None:
        self.obs: list[np.ndarray] = []
        self.act: list[np.ndarray] = []
        self.ratings: list[int] = []
        self.obs_b: list[np.ndarray] = []
        self.act_b: list[np.ndarray] = []
        self.preferences: list[float] = []

    def __len__(self) -> int:
        return len(self.obs)


class SyntheticFeedback:
    """The feedback schedule of one run: queries, oracle labels, retraining, snapshot swap."""

    def __init__(
        self,
        config: SyntheticConfig,
        *,
        ensemble: RewardEnsemble,
        recorder: SegmentRecorder,
        reward_env: LearnedRewardVecEnv,
        rng: np.random.Generator,
    ) -> None:
        self.config = config
        self.ensemble = ensemble
        self.recorder = recorder
        self.reward_env = reward_env
        self.rng = rng
        self.labels = _Labels()
        self._labels_trained = 0
        self.queries_asked = 0
        self.rounds: list[FeedbackRound] = []
        self.next_round_at = config.first_feedback_steps
        self.rounds_due = 0
        self.snapshot = RewardSnapshot.from_ensemble(ensemble)
        reward_env.set_reward_fn(self.snapshot)
        # The reward the learner saw during the rollout that just ended (before its round).
        self.rollout_snapshot = self.snapshot
        self.rating_teacher = RatingTeacher(config.teacher_range(), config.rating_noise)
        self.preference_teacher = PreferenceTeacher(config.preference_noise)

    @property
    def last_accuracy(self) -> float:
        reports = [r.report for r in self.rounds if r.report is not None]
        return reports[-1].accuracy if reports else float("nan")

    @property
    def last_spearman(self) -> float:
        trained = [r.reward_spearman for r in self.rounds if r.report is not None]
        return trained[-1] if trained else float("nan")

    def maybe_round(self, env_steps: int) -> FeedbackRound | None:
        """Run a feedback round if one is due at this rollout end."""
        self.rollout_snapshot = self.snapshot
        if env_steps < self.next_round_at:
            return None
        self.next_round_at = env_steps + self.config.feedback_every
        self.rounds_due += 1
        # Rounds short of candidates leave their queries due for the next round.
        due = min(self.config.label_budget, self.rounds_due * self.config.labels_per_round) - self.queries_asked
        if due <= 0:
            return None
        return self.run_round(env_steps, due)

    def run_round(self, env_steps: int, n_queries: int) -> FeedbackRound:
        started = time.perf_counter()
        if self.config.feedback == "rating":
            queries, labels = self._rate(n_queries)
        else:
            queries, labels = self._prefer(n_queries)
        self.queries_asked += queries
        report = None
        if len(self.labels) > 0 and labels > 0:
            report = self._retrain()
            self.snapshot = RewardSnapshot.from_ensemble(self.ensemble)
            # Between rollouts: the new reward labels the next rollout.
            self.reward_env.set_reward_fn(self.snapshot)
        record = FeedbackRound(
            env_steps=env_steps,
            queries=queries,
            labels=labels,
            labels_total=len(self.labels),
            report=report,
            reward_spearman=self._pool_spearman() if report is not None else float("nan"),
            class_counts=self._class_counts(),
            train_s=time.perf_counter() - started,
        )
        self.rounds.append(record)
        return record

    # -- queries ---------------------------------------------------------------------------

    def _member_returns(self, segments: list[SegmentData]) -> np.ndarray:
        return self.ensemble.member_segment_returns(*stack_segments(segments))  # (M, N)

    def _rate(self, needed: int) -> tuple[int, int]:
        """Ask for `needed` ratings (fewer if the pool is short); returns (asked, answered)."""
        needed = min(needed, len(self.recorder.pool))
        if needed == 0:
            return 0, 0
        offset, candidates = self.recorder.newest(needed * self.config.candidates_multiple)
        if self.config.query_selection == "uniform":
            chosen = select_uniform(len(candidates), needed, self.rng)
        else:
            chosen = select_top(rating_disagreement(self._member_returns(candidates)), needed)
        segments = self.recorder.take([offset + int(i) for i in chosen])
        ratings = self.rating_teacher.rate_returns(
            np.array([s.true_return for s in segments]),
            np.array([s.n_steps for s in segments]),
            self.config.n_classes,  # type: ignore[arg-type]
            self.rng,
        )
        answered = 0
        for segment, rating in zip(segments, ratings):
            if rating < 0:  # skipped
                continue
            self.labels.obs.append(segment.observations)
            self.labels.act.append(segment.actions)
            self.labels.ratings.append(int(rating))
            answered += 1
        return len(segments), answered

    def _prefer(self, needed: int) -> tuple[int, int]:
        """Ask for `needed` preferences over disjoint pairs; returns (asked, answered)."""
        needed = min(needed, len(self.recorder.pool) // 2)
        if needed == 0:
            return 0, 0
        offset, candidates = self.recorder.newest(2 * needed * self.config.candidates_multiple)
        # Disjoint random pairs of candidates; disagreement ranks them.
        order = self.rng.permutation(len(candidates))
        pairs = order[: len(order) // 2 * 2].reshape(-1, 2)
        if self.config.query_selection == "uniform":
            chosen = select_uniform(len(pairs), needed, self.rng)
        else:
            returns = self._member_returns(candidates)
            chosen = select_top(preference_disagreement(returns[:, pairs[:, 0]], returns[:, pairs[:, 1]]), needed)
        segments = self.recorder.take([offset + int(j) for i in chosen for j in pairs[i]])
        seg_a, seg_b = segments[0::2], segments[1::2]
        answers = self.preference_teacher.prefer_returns(
            np.array([s.true_return for s in seg_a]),
            np.array([s.true_return for s in seg_b]),
            np.array([s.n_steps for s in seg_a]),
            self.rng,
            n_steps_b=np.array([s.n_steps for s in seg_b]),
        )
        answered = 0
        for a, b, answer in zip(seg_a, seg_b, answers):
            if np.isnan(answer):  # skipped
                continue
            self.labels.obs.append(a.observations)
            self.labels.act.append(a.actions)
            self.labels.obs_b.append(b.observations)
            self.labels.act_b.append(b.actions)
            self.labels.preferences.append(float(answer))
            answered += 1
        return len(seg_a), answered

    # -- reward model ----------------------------------------------------------------------

    def _retrain(self) -> TrainReport:
        labels = self.labels
        # Labels are only ever appended: those past the last round's count are new.
        new = np.arange(len(labels)) >= self._labels_trained
        self._labels_trained = len(labels)
        if self.config.feedback == "rating":
            return self.ensemble.train_ratings(
                np.stack(labels.obs), np.stack(labels.act), np.array(labels.ratings),
                self.config.n_classes,  # type: ignore[arg-type]
                self.rng, new=new,
            )
        return self.ensemble.train_preferences(
            np.stack(labels.obs), np.stack(labels.act), np.stack(labels.obs_b), np.stack(labels.act_b),
            np.array(labels.preferences), self.rng, new=new,
        )

    def _pool_spearman(self) -> float:
        """Held-out check: predicted vs true returns over (up to 500 of) the unlabelled pool."""
        _, segments = self.recorder.newest(500)
        if len(segments) < 2:
            return float("nan")
        predicted = self._member_returns(segments).mean(axis=0)
        return spearman(predicted, np.array([s.true_return for s in segments]))

    def _class_counts(self) -> tuple[int, ...]:
        if self.config.feedback == "rating":
            counts = np.bincount(np.array(self.labels.ratings, dtype=np.int64), minlength=self.config.n_classes)
            return tuple(int(c) for c in counts)
        prefs = np.array(self.labels.preferences)
        return (int((prefs == 0).sum()), int((prefs == 1).sum()), int((prefs == 0.5).sum()))


class _SyntheticCallback(BaseCallback):
    """Collects finished episodes during a rollout; runs the feedback schedule at its end."""

    def __init__(self, feedback: SyntheticFeedback | None, started: float) -> None:
        super().__init__()
        self.feedback = feedback
        self.started = started
        self.rows: list[RolloutRow] = []
        self._episode_returns: list[float] = []

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", ()):
            episode = info.get("episode")
            if episode is not None:  # Monitor, under the reward swap: the env's own return
                self._episode_returns.append(float(episode["r"]))
        return True

    def _on_rollout_end(self) -> None:
        steps = int(self.model.num_timesteps)
        feedback = self.feedback
        if feedback is not None:
            feedback.maybe_round(steps)
        buffer = list(self.model.ep_info_buffer or [])
        self.rows.append(
            RolloutRow(
                env_steps=steps,
                true_return=float(np.mean(self._episode_returns)) if self._episode_returns else float("nan"),
                episodes=len(self._episode_returns),
                true_return_last100=float(np.mean([e["r"] for e in buffer])) if buffer else float("nan"),
                labels_used=len(feedback.labels) if feedback else 0,
                queries_asked=feedback.queries_asked if feedback else 0,
                reward_accuracy=feedback.last_accuracy if feedback else float("nan"),
                reward_spearman=feedback.last_spearman if feedback else float("nan"),
                wall_s=time.perf_counter() - self.started,
            )
        )
        self._episode_returns = []


def run_synthetic(config: SyntheticConfig, rng: np.random.Generator) -> SyntheticResult:
    """Train PPO for `config.total_steps` with synthetic feedback (or the true reward).

    Args:
        config: the run.
        rng: source of query selection, pairing, teacher noise and the ensemble's shuffles.
    Returns:
        per-rollout rows, per-round records, the wall time, and the trained learner.
    """
    started = time.perf_counter()
    route_mujoco_warnings()
    torch.set_num_threads(config.ppo.torch_threads)
    venv = make_vec_env(config.env_id, dict(config.env_kwargs), seed=config.seed, n_envs=config.n_envs)
    feedback: SyntheticFeedback | None = None
    ensemble: RewardEnsemble | None = None
    if config.feedback == "true-reward":
        env: VecEnv = venv
    else:
        obs_dim, act_dim = obs_act_dims(venv)
        recorder = SegmentRecorder(venv, segment_steps=config.segment_steps, pool_size=config.pool_size)
        ensemble = RewardEnsemble(obs_dim, act_dim, config.reward, seed=config.seed)
        # Until the first labels the learner sees the untrained ensemble's reward, as in the worker.
        reward_env = LearnedRewardVecEnv(recorder, RewardSnapshot.from_ensemble(ensemble))
        feedback = SyntheticFeedback(config, ensemble=ensemble, recorder=recorder, reward_env=reward_env, rng=rng)
        env = reward_env
    buffer_class = RelabellingRolloutBuffer if feedback is not None else None
    model = make_ppo(env, config.ppo, seed=config.seed, rollout_buffer_class=buffer_class)
    if feedback is not None:
        feedback.reward_env.attach(model)
    callback = _SyntheticCallback(feedback, started)
    model.learn(total_timesteps=config.total_steps, callback=callback)
    env.close()
    return SyntheticResult(
        config=config,
        rows=callback.rows,
        rounds=feedback.rounds if feedback else [],
        wall_s=time.perf_counter() - started,
        model=model,
        ensemble=ensemble,
        snapshot=feedback.rollout_snapshot if feedback else None,
    )
