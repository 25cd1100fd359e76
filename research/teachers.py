"""Synthetic teachers: scripted raters that answer from the environment's true reward.

A rating teacher bins a segment's true return into n evenly spaced classes over a
per-environment range (docs/teachers.md); a preference teacher picks the segment with the larger
true return. Both take the noise models of BPref (Lee et al. 2021) — stochastic, myopic,
mistake, skip and (for preferences) equal — as described in docs/teachers.md.

`label_queries` answers a participant's queries with such a teacher, looking up each query's
ground truth in the database, either through the web API (`label_through_api`; `python -m
research.teachers --participant-url ...` runs it) or in process (research.participant_client).
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import httpx
import numpy as np
import torch
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

import trainer  # noqa: F401  (sets MUJOCO_GL before anything loads mujoco)
from app.models import Clip, Query, Segment, class_count
from app.raters.agreement import Agreement, retest_agreement
from research.participant_client import (
    InProcessParticipant,
    ParticipantClient,
    ServedQuery,
    split_participant_url,  # noqa: F401  (re-exported: the command line's link parsing)
)
from trainer.rl.losses import rating_probabilities

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------
# Ranges


@dataclass(frozen=True)
class RatingRange:
    """The reward range a rating teacher divides evenly into classes.

    In units of mean true reward per step, so it fits any segment length: a segment of k steps
    is rated against [k·lo, k·hi].
    """

    lo: float
    hi: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.hi > self.lo):
            raise ValueError(f"need finite lo < hi, got lo={self.lo}, hi={self.hi}")


# Measured, not guessed (`python -m research.teacher_ranges --ppo-steps 100000`, seed 0; the
# command, the machine and the numbers behind each value are in docs/teachers.md):
# lo = 5th percentile of the per-step mean true reward of 50-step segments of a uniformly random
# policy; hi = 95th percentile over segments of stable-baselines3 PPO trained on the true reward
# for only 100k steps. That budget is small: hi is far below what a well-trained agent reaches
# (for Ant-v5 and Swimmer-v5 the PPO policy was hardly better than random), so a learning agent
# soon earns the top class. Pass your own RatingRange for other settings or env kwargs.
DEFAULT_RANGES: dict[str, RatingRange] = {
    # hi: rl-baselines3-zoo's tuned PPO at 1 M steps, per step (docs/teachers.md, "Ranges that
    # do not saturate"); lo: a random policy's segments, measured. HalfCheetah's lo is −hi:
    # running backwards as well as tuned PPO runs forwards, since with the random policy's lo every
    # segment PPO produced early on was in the lowest class (docs/teachers.md, "A floor under
    # what the learner does").
    "HalfCheetah-v5": RatingRange(lo=-5.819, hi=5.819),
    "Walker2d-v5": RatingRange(lo=-0.338, hi=2.997),
    "Hopper-v5": RatingRange(lo=-0.784, hi=2.410),
    "Swimmer-v5": RatingRange(lo=-0.204, hi=0.105),
    "Ant-v5": RatingRange(lo=-0.794, hi=0.225),
    # The paper's own rule for DeepMind Control, which pays [0, 1] a step: "the maximum possible
    # reward range for a segment", evenly divided (a k-step segment rates on [0, k]).
    "dm_control/walker-walk-v0": RatingRange(lo=0.0, hi=1.0),
    "dm_control/quadruped-walk-v0": RatingRange(lo=0.0, hi=1.0),
}


# ---------------------------------------------------------------------------------------------
# Shared helpers


def myopic_weights(n_steps: int, gamma: float) -> np.ndarray:
    """Weights γ^(k−1−t) for t = 0..k−1: the last step weighs 1, earlier ones less.

    Returns:
        (k,) weights.
    """
    return gamma ** np.arange(n_steps - 1, -1, -1, dtype=np.float64)


def _as_batch(rewards: np.ndarray, name: str) -> np.ndarray:
    """(k,) or (B, k) per-step rewards as a float64 (B, k) array."""
    array = np.asarray(rewards, dtype=np.float64)
    if array.ndim == 1:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] == 0:
        raise ValueError(f"{name} must have shape (k,) or (B, k) with k >= 1, got {np.shape(rewards)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array


def _steps_array(n_steps: int | np.ndarray, size: int) -> np.ndarray:
    steps = np.broadcast_to(np.asarray(n_steps, dtype=np.float64), (size,)).copy()
    if np.any(steps < 1):
        raise ValueError("n_steps must be at least 1")
    return steps


def _returns_array(returns: np.ndarray | float, name: str) -> np.ndarray:
    array = np.atleast_1d(np.asarray(returns, dtype=np.float64))
    if array.ndim != 1:
        raise ValueError(f"{name} must have shape (B,), got {np.shape(returns)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array


def _check_probability(value: float, name: str) -> None:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must lie in [0, 1], got {value}")


def _check_gamma(gamma: float) -> None:
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"myopic_gamma must lie in (0, 1], got {gamma}")


def _check_beta(beta: float | None) -> None:
    if beta is not None and not beta > 0:
        raise ValueError(f"beta must be positive or None, got {beta}")


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


# ---------------------------------------------------------------------------------------------
# Ratings


def oracle_rating(
    returns: np.ndarray | float, n_steps: int | np.ndarray, n_classes: int, rating_range: RatingRange
) -> np.ndarray:
    """The noiseless rating: class = floor((R − k·lo) / (k·(hi − lo)) · n), clipped to 0..n−1.

    A return exactly on an inner boundary gets the upper class; returns below k·lo are class 0
    and returns at or above k·hi class n−1.

    Args:
        returns: (B,) segment returns R.
        n_steps: k, an int or (B,) per segment (for a myopic teacher: the sum of the weights).
        n_classes: n ≥ 2.
        rating_range: per-step [lo, hi].
    Returns:
        (B,) int64 classes.
    """
    if n_classes < 2:
        raise ValueError(f"n_classes must be at least 2, got {n_classes}")
    returns = _returns_array(returns, "returns")
    steps = _steps_array(n_steps, returns.size)
    lo, hi = rating_range.lo, rating_range.hi
    # Multiply before dividing, so returns on a boundary land on it exactly where they can.
    position = (returns - steps * lo) * n_classes / (steps * (hi - lo))
    return np.clip(np.floor(position), 0, n_classes - 1).astype(np.int64)


@dataclass(frozen=True)
class RatingNoise:
    """How a synthetic rater departs from the oracle (the rating analogues of BPref's models).

    Applied in this order: skip, then the class (stochastic or deterministic, on the myopic
    return), then a mistake.
    """

    # Stochastic: sample the class from Q(i) = softmax_i(−β (x − i/n)(x − (i+1)/n)), the
    # learner's own class model with k = β over the teacher's evenly spaced bins, where
    # x = (R − k·lo) / (k·(hi − lo)). None: deterministic (the oracle).
    beta: float | None = None
    # Probability of answering a neighbouring class instead (down or up with equal chance,
    # clipped to 0..n−1, so at the end classes half of these stay put).
    mistake: float = 0.0
    # Weight of step t (0-based, of k) is γ^(k−1−t): later steps count more. The weighted return
    # is rated against the weighted range [Σw·lo, Σw·hi]. 1 = not myopic.
    myopic_gamma: float = 1.0
    # Skip (answer −1) when the segment's mean true reward per step (unweighted) is below this.
    skip_below: float | None = None
    # A scale that follows what the rater has seen: rate against the lowest and highest mean
    # reward per step of the last `scale_window` segments it rated (this one included), as people
    # spread their classes over the clips they are shown, instead of the fixed range. None: the
    # fixed range (the paper's synthetic rater). Until two of them differ, the fixed range.
    scale_window: int | None = None

    def __post_init__(self) -> None:
        _check_beta(self.beta)
        _check_probability(self.mistake, "mistake")
        _check_gamma(self.myopic_gamma)
        if self.scale_window is not None and self.scale_window < 2:
            raise ValueError(f"scale_window must be at least 2 segments, got {self.scale_window}")


SKIP_RATING = -1


class RatingTeacher:
    """Rates segments from their true rewards; −1 means skipped (no answer)."""

    def __init__(self, rating_range: RatingRange, noise: RatingNoise | None = None) -> None:
        self.rating_range = rating_range
        self.noise = noise or RatingNoise()
        window = self.noise.scale_window
        self._seen: collections.deque[float] | None = collections.deque(maxlen=window) if window else None

    def _scale(self, mean_per_step: np.ndarray) -> RatingRange:
        """The range this batch is rated against: the fixed one, or what was seen (see RatingNoise)."""
        if self._seen is None:
            return self.rating_range
        self._seen.extend(float(x) for x in mean_per_step)
        lo, hi = min(self._seen), max(self._seen)
        return RatingRange(lo, hi) if hi > lo else self.rating_range

    def rate(self, segment_rewards: np.ndarray, n_classes: int, rng: np.random.Generator) -> np.ndarray:
        """Rate segments given their per-step true rewards.

        Args:
            segment_rewards: (k,) one segment or (B, k) a batch of k-step segments.
            n_classes: n ≥ 2.
            rng: the only source of randomness.
        Returns:
            int64 classes in 0..n−1, or −1 for a skip; shape () for one segment, else (B,).
        """
        rewards = _as_batch(segment_rewards, "segment_rewards")
        k = rewards.shape[1]
        weights = myopic_weights(k, self.noise.myopic_gamma)
        labels = self._rate(
            weighted=rewards @ weights,
            weight_sum=np.full(rewards.shape[0], weights.sum()),
            mean_per_step=rewards.mean(axis=1),
            n_classes=n_classes,
            rng=rng,
        )
        return labels.reshape(np.shape(segment_rewards)[:-1])

    def rate_returns(
        self, returns: np.ndarray, n_steps: int | np.ndarray, n_classes: int, rng: np.random.Generator
    ) -> np.ndarray:
        """Rate segments known only by their true return (a non-myopic teacher only).

        Args:
            returns: (B,) segment true returns R.
            n_steps: k, an int or (B,) per segment.
            n_classes: n ≥ 2.
            rng: the only source of randomness.
        Returns:
            (B,) int64 classes in 0..n−1, or −1 for a skip.
        """
        if self.noise.myopic_gamma != 1.0:
            raise ValueError("a myopic teacher needs per-step rewards: call rate(), not rate_returns()")
        returns = _returns_array(returns, "returns")
        steps = _steps_array(n_steps, returns.size)
        return self._rate(
            weighted=returns, weight_sum=steps, mean_per_step=returns / steps, n_classes=n_classes, rng=rng
        )

    def _rate(
        self,
        *,
        weighted: np.ndarray,
        weight_sum: np.ndarray,
        mean_per_step: np.ndarray,
        n_classes: int,
        rng: np.random.Generator,
    ) -> np.ndarray:
        if n_classes < 2:
            raise ValueError(f"n_classes must be at least 2, got {n_classes}")
        noise, size = self.noise, weighted.size
        scale = self._scale(mean_per_step)
        if noise.beta is None:
            labels = oracle_rating(weighted, weight_sum, n_classes, scale)
        else:
            lo, hi = scale.lo, scale.hi
            position = (weighted - weight_sum * lo) / (weight_sum * (hi - lo))  # unclipped
            boundaries = torch.linspace(0.0, 1.0, n_classes + 1, dtype=torch.float64)
            q = rating_probabilities(torch.from_numpy(position), boundaries, k=noise.beta).numpy()
            draws = rng.random(size)
            labels = np.minimum((np.cumsum(q, axis=1) < draws[:, None]).sum(axis=1), n_classes - 1)
            labels = labels.astype(np.int64)
        if noise.mistake > 0:
            wrong = rng.random(size) < noise.mistake
            step = rng.integers(0, 2, size=size) * 2 - 1
            labels = np.clip(labels + wrong * step, 0, n_classes - 1)
        if noise.skip_below is not None:
            labels = np.where(mean_per_step < noise.skip_below, SKIP_RATING, labels)
        return labels.astype(np.int64)


# ---------------------------------------------------------------------------------------------
# Preferences


@dataclass(frozen=True)
class PreferenceNoise:
    """BPref's noise models of a preference teacher (Lee et al. 2021).

    Applied in this order: the choice (Bradley–Terry or perfect, on the myopic returns), a
    mistake, then "equally good" and skip, which use the unweighted true returns and override.
    """

    # Bradley–Terry rationality: P(b ≻ a) = sigmoid(β (R_b − R_a)) on (myopic) segment returns,
    # so β is in units of 1 / return. None: perfectly rational (the larger return wins).
    beta: float | None = None
    # Probability of flipping a strict answer (0 ↔ 1).
    mistake: float = 0.0
    # Weight of step t (0-based, of k) is γ^(k−1−t): later steps count more. 1 = not myopic.
    myopic_gamma: float = 1.0
    # Skip (nan) when both segments' mean true reward per step is below this.
    skip_below: float | None = None
    # Answer 0.5 when the segments' mean true rewards per step differ by at most this.
    equal_within: float | None = None

    def __post_init__(self) -> None:
        _check_beta(self.beta)
        _check_probability(self.mistake, "mistake")
        _check_gamma(self.myopic_gamma)
        if self.equal_within is not None and self.equal_within < 0:
            raise ValueError(f"equal_within must be non-negative, got {self.equal_within}")


class PreferenceTeacher:
    """Compares segment pairs: 0 = a better, 1 = b better, 0.5 = equally good, nan = skipped.

    The perfect teacher answers 0.5 on an exactly equal return.
    """

    def __init__(self, noise: PreferenceNoise | None = None) -> None:
        self.noise = noise or PreferenceNoise()

    def prefer(self, rewards_a: np.ndarray, rewards_b: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Compare pairs of segments given their per-step true rewards.

        Args:
            rewards_a, rewards_b: (k,) or (B, k) per-step rewards of the two segments of each
                pair (a's and b's k may differ; myopic weights align to each segment's end).
            rng: the only source of randomness.
        Returns:
            float64 answers in {0, 0.5, 1, nan}; shape () for one pair, else (B,).
        """
        a, b = _as_batch(rewards_a, "rewards_a"), _as_batch(rewards_b, "rewards_b")
        if a.shape[0] != b.shape[0]:
            raise ValueError(f"need as many a as b segments, got {a.shape[0]} and {b.shape[0]}")
        gamma = self.noise.myopic_gamma
        answers = self._prefer(
            weighted_a=a @ myopic_weights(a.shape[1], gamma),
            weighted_b=b @ myopic_weights(b.shape[1], gamma),
            mean_a=a.mean(axis=1),
            mean_b=b.mean(axis=1),
            rng=rng,
        )
        return answers.reshape(np.shape(rewards_a)[:-1])

    def prefer_returns(
        self,
        returns_a: np.ndarray,
        returns_b: np.ndarray,
        n_steps: int | np.ndarray,
        rng: np.random.Generator,
        n_steps_b: int | np.ndarray | None = None,
    ) -> np.ndarray:
        """Compare pairs known only by their true returns (a non-myopic teacher only).

        Args:
            returns_a, returns_b: (B,) true returns of the two segments of each pair.
            n_steps: k of segment a (and of b unless n_steps_b is given), int or (B,); used by
                the per-step thresholds skip_below and equal_within.
            rng: the only source of randomness.
        Returns:
            (B,) float64 answers in {0, 0.5, 1, nan}.
        """
        if self.noise.myopic_gamma != 1.0:
            raise ValueError("a myopic teacher needs per-step rewards: call prefer(), not prefer_returns()")
        ra, rb = _returns_array(returns_a, "returns_a"), _returns_array(returns_b, "returns_b")
        if ra.size != rb.size:
            raise ValueError(f"need as many a as b returns, got {ra.size} and {rb.size}")
        ka = _steps_array(n_steps, ra.size)
        kb = _steps_array(n_steps if n_steps_b is None else n_steps_b, rb.size)
        return self._prefer(weighted_a=ra, weighted_b=rb, mean_a=ra / ka, mean_b=rb / kb, rng=rng)

    def _prefer(
        self,
        *,
        weighted_a: np.ndarray,
        weighted_b: np.ndarray,
        mean_a: np.ndarray,
        mean_b: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        noise, size = self.noise, weighted_a.size
        if noise.beta is None:
            answers = np.where(weighted_b > weighted_a, 1.0, np.where(weighted_b < weighted_a, 0.0, 0.5))
        else:
            p_b = _sigmoid(noise.beta * (weighted_b - weighted_a))
            answers = (rng.random(size) < p_b).astype(np.float64)
        if noise.mistake > 0:
            flip = (rng.random(size) < noise.mistake) & (answers != 0.5)
            answers = np.where(flip, 1.0 - answers, answers)
        if noise.equal_within is not None:
            answers = np.where(np.abs(mean_a - mean_b) <= noise.equal_within, 0.5, answers)
        if noise.skip_below is not None:
            answers = np.where((mean_a < noise.skip_below) & (mean_b < noise.skip_below), np.nan, answers)
        return answers.astype(np.float64)


# ---------------------------------------------------------------------------------------------
# Labelling through the participant web API


@dataclass
class ScriptedRater:
    """The teachers a scripted participant uses, one per query kind (None: that kind is an error)."""

    rating: RatingTeacher | None = None
    preference: PreferenceTeacher | None = None
    # Number of rating classes; None takes it from each query's `classes`.
    n_classes: int | None = None


def teacher_consistency(
    teacher: RatingTeacher | PreferenceTeacher,
    returns: np.ndarray,
    n_steps: int,
    rng: np.random.Generator,
    *,
    n_classes: int | None = None,
    returns_b: np.ndarray | None = None,
) -> Agreement:
    """A synthetic teacher's test–retest agreement, by the rule a participant's is measured
    (app.raters.agreement): every segment (or pair, with `returns_b`) answered twice, each time with
    the teacher's own noise; pairs with a skip in them are left out, as a skipped repeat is.
    So a researcher can set a real rater's κ beside a simulated one's."""
    if isinstance(teacher, RatingTeacher):
        if n_classes is None:
            raise ValueError("a rating teacher needs n_classes")
        first, again = (teacher.rate_returns(returns, n_steps, n_classes, rng) for _ in range(2))
        pairs = [(int(a), int(b)) for a, b in zip(first, again) if a != SKIP_RATING and b != SKIP_RATING]
        return retest_agreement("rating", pairs, n_classes=n_classes)
    if returns_b is None:
        raise ValueError("a preference teacher needs returns_b: the second segment of each pair")
    first, again = (teacher.prefer_returns(returns, returns_b, n_steps, rng) for _ in range(2))
    decided = [(float(a), float(b)) for a, b in zip(first, again) if not (math.isnan(a) or math.isnan(b))]
    return retest_agreement("preference", decided)


@dataclass
class TeacherStats:
    """What a scripted participant did."""

    labels: int = 0  # answers stored (skips not counted)
    skips: int = 0
    conflicts: int = 0  # 409s: the query was answered or taken meanwhile
    retries: int = 0  # requests repeated after a 5xx or a connection error
    empty_polls: int = 0  # nothing ready
    elapsed_s: float = 0.0
    stopped: str = ""  # "max_labels", "deadline", "queue_empty" or "done"
    # query_id -> answer sent: a class, a preference, or None for a skip.
    answers: dict[int, int | float | None] = field(default_factory=dict)

    @property
    def answered(self) -> int:
        return self.labels + self.skips


@dataclass(frozen=True)
class GroundTruth:
    true_return: float | None
    n_steps: int


def ground_truth(session: Session, query_id: int) -> list[GroundTruth]:
    """The true return and length of each segment a query shows, in clip order (reads only)."""
    query = session.get(Query, query_id)
    if query is None:
        raise LookupError(f"query {query_id} is not in the database")
    clip_ids = [query.clip_a_id] + ([query.clip_b_id] if query.clip_b_id is not None else [])
    rows = session.execute(
        select(Clip.id, Segment.true_return, Segment.n_steps)
        .join(Segment, Segment.id == Clip.segment_id)
        .where(Clip.id.in_(clip_ids))
    ).all()
    by_id = {row[0]: GroundTruth(row[1], int(row[2])) for row in rows}
    return [by_id[cid] for cid in clip_ids]


def answer_query(
    query: ServedQuery, truths: list[GroundTruth], rater: ScriptedRater, rng: np.random.Generator
) -> int | float | None:
    """The teacher's answer to one served query; None is a skip."""
    if any(t.true_return is None for t in truths):
        log.warning("query %s: a segment has no true return; skipping", query.query_id)
        return None
    if query.kind == "rating":
        if rater.rating is None:
            raise RuntimeError(f"query {query.query_id} is a rating query and no rating teacher is set")
        n_classes = rater.n_classes or class_count(query.kind, query.classes) or 0
        if n_classes < 2:
            raise RuntimeError("the API gave fewer than 2 classes; pass n_classes")
        (truth,) = truths
        rating = int(rater.rating.rate_returns(np.array([truth.true_return]), truth.n_steps, n_classes, rng)[0])
        return None if rating == SKIP_RATING else rating
    if query.kind == "preference":
        if rater.preference is None:
            raise RuntimeError(f"query {query.query_id} is a preference query and no preference teacher is set")
        a, b = truths
        answer = float(
            rater.preference.prefer_returns(
                np.array([a.true_return]), np.array([b.true_return]), a.n_steps, rng, n_steps_b=b.n_steps
            )[0]
        )
        return None if math.isnan(answer) else answer
    raise RuntimeError(f"unknown query kind {query.kind!r}")


def as_rater(teacher: ScriptedRater | RatingTeacher | PreferenceTeacher) -> ScriptedRater:
    if isinstance(teacher, ScriptedRater):
        return teacher
    return ScriptedRater(rating=teacher) if isinstance(teacher, RatingTeacher) else ScriptedRater(preference=teacher)


def label_queries(
    participant: ParticipantClient | InProcessParticipant,
    session_factory: sessionmaker[Session],
    teacher: ScriptedRater | RatingTeacher | PreferenceTeacher,
    *,
    rng: np.random.Generator,
    max_labels: int | None = None,
    deadline_s: float | None = None,
    allowance: Callable[[], int | None] | None = None,
    done: Callable[[], bool] | None = None,
    watch_s: Callable[[ServedQuery], float] | None = None,
) -> TeacherStats:
    """Answer a participant's queries with a teacher until a limit is reached.

    The teacher answers from the ground truth of each query's segments (read from
    `session_factory`). Stops after `max_labels` answers (skips count), when `deadline_s`
    seconds have passed, when `done()` says so, or — with none of the last two — at the first
    empty queue; otherwise an empty queue waits and asks again. `allowance()` caps the answers
    given so far (a label schedule; None: no cap now); `watch_s(query)` is how long to watch a
    query's clips before answering (a person's pace).
    """
    rater = as_rater(teacher)
    stats = TeacherStats()
    start = time.monotonic()
    deadline = None if deadline_s is None else start + deadline_s
    waits = deadline is not None or done is not None
    try:
        while True:
            if max_labels is not None and stats.answered >= max_labels:
                stats.stopped = "max_labels"
                break
            if deadline is not None and time.monotonic() >= deadline:
                stats.stopped = "deadline"
                break
            if done is not None and done():
                stats.stopped = "done"
                break
            cap = allowance() if allowance is not None else None
            if cap is not None and stats.answered >= cap:
                time.sleep(participant.retry_after_s)
                continue
            query = participant.next()
            if query is None:
                if not waits:
                    stats.stopped = "queue_empty"
                    break
                pause = participant.retry_after_s
                time.sleep(max(0.0, min(pause, deadline - time.monotonic())) if deadline is not None else pause)
                continue
            with session_factory() as session:
                truths = ground_truth(session, query.query_id)
            answer = answer_query(query, truths, rater, rng)
            if watch_s is not None:
                time.sleep(max(0.0, watch_s(query)))
            result = participant.label(query, answer)
            if not result.stored:
                stats.conflicts += 1
                continue
            stats.answers[query.query_id] = answer
            if answer is None:
                stats.skips += 1
            else:
                stats.labels += 1
            log.debug("query %s: %s", query.query_id, answer)
    finally:
        stats.elapsed_s = time.monotonic() - start
        stats.retries = participant.stats.retries
        stats.empty_polls = participant.stats.empty_polls
    return stats


def label_through_api(
    participant_url: str,
    session_factory: sessionmaker[Session],
    teacher: ScriptedRater | RatingTeacher | PreferenceTeacher,
    *,
    max_labels: int | None = None,
    deadline_s: float | None = None,
    rng: np.random.Generator,
    http: httpx.Client | None = None,
) -> TeacherStats:
    """Label as a participant through the real web API (research.participant_client) until a
    limit is reached; see `label_queries`. `http`: a client to use (a FastAPI TestClient in
    tests); by default one is made and closed."""
    with ParticipantClient(participant_url, http=http) as client:
        client.start()
        return label_queries(client, session_factory, teacher, rng=rng, max_labels=max_labels, deadline_s=deadline_s)


# ---------------------------------------------------------------------------------------------
# Command line


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m research.teachers",
        description="A scripted participant: labels through the web API from the clips' true returns.",
    )
    parser.add_argument("--participant-url", required=True, help="the participant link, http://host:port/p/<token>")
    parser.add_argument("--database-url", required=True, help="the study database (only read), for ground truth")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--env", choices=sorted(DEFAULT_RANGES), help="rate against this env's measured range")
    where.add_argument("--range", nargs=2, type=float, metavar=("LO", "HI"), help="per-step reward range")
    parser.add_argument("--n-classes", type=int, help="rating classes (default: as many as the API's classes)")
    parser.add_argument("--rating-beta", type=float, help="stochastic rater: sample from Q with this k")
    parser.add_argument("--preference-beta", type=float, help="Bradley–Terry rationality, per unit of return")
    parser.add_argument("--mistake", type=float, default=0.0, help="probability of a neighbouring class / a flip")
    parser.add_argument("--skip-below", type=float, help="skip when the mean true reward per step is below this")
    parser.add_argument("--equal-within", type=float, help="preferences: 0.5 when per-step means are this close")
    parser.add_argument("--max-labels", type=int, help="stop after this many answers (skips count)")
    parser.add_argument("--seconds", type=float, help="stop after this long; waits on an empty queue till then")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-v", "--verbose", action="store_true")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(message)s")
    from app.db import make_engine, make_session_factory

    rating_range = DEFAULT_RANGES[args.env] if args.env else RatingRange(*args.range)
    rater = ScriptedRater(
        rating=RatingTeacher(
            rating_range, RatingNoise(beta=args.rating_beta, mistake=args.mistake, skip_below=args.skip_below)
        ),
        preference=PreferenceTeacher(
            PreferenceNoise(
                beta=args.preference_beta, mistake=args.mistake, skip_below=args.skip_below,
                equal_within=args.equal_within,
            )
        ),
        n_classes=args.n_classes,
    )
    engine = make_engine(args.database_url)
    try:
        stats = label_through_api(
            args.participant_url,
            make_session_factory(engine),
            rater,
            max_labels=args.max_labels,
            deadline_s=args.seconds,
            rng=np.random.default_rng(args.seed),
        )
    finally:
        engine.dispose()
    log.info(
        "stopped (%s) after %.1f s: %d labels, %d skips, %d conflicts, %d retries, %d empty polls",
        stats.stopped, stats.elapsed_s, stats.labels, stats.skips, stats.conflicts, stats.retries,
        stats.empty_polls,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
