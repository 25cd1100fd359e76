"""Retraining a run's reward ensemble on its labels: when a round is due, the round itself, and
what it logs. One rule for a live run (trainer.worker.FeedbackLoop) and a dataset run
(trainer.dataset_run)."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from sqlalchemy.orm import Session

from app.models import utcnow
from app.vocabulary import MetricName
from run_settings.run import RunConfig
from trainer import store
from trainer.rl.evaluation import held_out_spearman
from trainer.rl.reward_model import RewardEnsemble, TrainReport
from trainer.rl.segments import SegmentData


def retrain_due(session: Session, *, run_id: int, config: RunConfig, trained_label_ids: Sequence[int]) -> bool:
    """True once `retrain_every` labels have come since the last round, or fewer (or undos) have
    settled for `retrain_idle_s`."""
    count, newest = store.trainable_label_stats(session, run_id=run_id)
    if count == 0:
        return False
    if count - len(trained_label_ids) >= config.retrain_every:
        return True
    stale = newest is not None and (utcnow() - newest).total_seconds() >= config.retrain_idle_s
    if not stale:
        return False
    return tuple(store.trainable_label_ids(session, run_id=run_id, kind=config.feedback_kind)) != tuple(
        trained_label_ids
    )


def train_on(
    ensemble: RewardEnsemble, labels: store.RatingLabels | store.PreferenceLabels, *, n_classes: int | None,
    rng: np.random.Generator, new: np.ndarray,
) -> TrainReport:  # fmt: skip
    """One round of training `ensemble` (in place) on `labels`, `new` marking those it has not seen."""
    if isinstance(labels, store.RatingLabels):
        assert n_classes is not None
        return ensemble.train_ratings(labels.observations, labels.actions, labels.ratings, n_classes, rng, new=new)
    return ensemble.train_preferences(
        labels.observations_a, labels.actions_a, labels.observations_b, labels.actions_b, labels.preferences, rng,
        new=new,
    )


@dataclass(frozen=True)
class Retrained:
    """A finished round: the trained copy of the ensemble, what it was trained on, how it went."""

    ensemble: RewardEnsemble
    labels: store.RatingLabels | store.PreferenceLabels
    report: TrainReport
    seconds: float


def train_round(
    ensemble: RewardEnsemble, labels: store.RatingLabels | store.PreferenceLabels, *, n_classes: int | None,
    rng: np.random.Generator, new: np.ndarray,
) -> Retrained:  # fmt: skip
    """`train_on` a copy the caller made (in the retraining thread), timed."""
    started = time.perf_counter()
    report = train_on(ensemble, labels, n_classes=n_classes, rng=rng, new=new)
    return Retrained(ensemble, labels, report, time.perf_counter() - started)


def round_metrics(
    ensemble: RewardEnsemble, report: TrainReport, seconds: float, unlabelled: Sequence[SegmentData]
) -> dict[str, float]:
    """A round's metrics; with the held-out check of the new model on unlabelled segments (none
    while fewer than two, or all of one true return)."""
    values = {
        MetricName.REWARD_LOSS: report.loss,
        MetricName.REWARD_ACCURACY: report.accuracy,
        MetricName.LABELS_USED: report.n_labels,
        MetricName.REWARD_TRAIN_SECONDS: seconds,
    }
    held_out = held_out_spearman(ensemble, list(unlabelled))
    if math.isfinite(held_out):
        values[MetricName.REWARD_SPEARMAN] = held_out
    return values
