"""Retraining a run's reward ensemble on its labels: when a round is due, the round itself, what
it logs, and the `Retrainer` that runs rounds in the background. One rule for a live run
(trainer.worker.FeedbackLoop) and a dataset run (trainer.dataset_run)."""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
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


class Retrainer:
    """A run's reward ensemble, the labels it was trained on, and its rounds: one at a time, in a
    background thread, on a copy. torch releases the GIL in its kernels, so the run goes on (PPO
    steps, the queue is topped up) with the ensemble it has until `finish` swaps the new one in.

    `rng` is the run's own generator: each round spawns its child from it when it starts, so a
    run's draws come in the same order on any machine. A resumed run passes its checkpoint's
    ensemble and the label ids it was trained on."""

    def __init__(
        self, ensemble: RewardEnsemble, *, run_id: int, config: RunConfig, rng: np.random.Generator,
        trained_label_ids: Sequence[int] = (),
    ) -> None:  # fmt: skip
        self.ensemble = ensemble
        self.run_id = run_id
        self.config = config
        self.rng = rng
        self.trained_label_ids: tuple[int, ...] = tuple(trained_label_ids)
        # The labels the current ensemble was trained on (entropy selection needs them); None
        # until a round on this worker finishes.
        self.labelled: store.RatingLabels | store.PreferenceLabels | None = None
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"retrain-run-{run_id}")
        self._round: Future[Retrained] | None = None

    @property
    def busy(self) -> bool:
        """A round is under way (or finished and not yet swapped in)."""
        return self._round is not None

    def due(self, session: Session) -> bool:
        """No round is under way and one is due (`retrain_due`)."""
        return not self.busy and retrain_due(
            session, run_id=self.run_id, config=self.config, trained_label_ids=self.trained_label_ids
        )

    def start(self, session: Session) -> bool:
        """Start a round on a copy of the ensemble, on every trainable label; False if one is under
        way or the labels are those it was trained on."""
        if self.busy:
            return False
        labels = store.load_labels(session, run_id=self.run_id, kind=self.config.feedback_kind)
        if not labels.label_ids or tuple(labels.label_ids) == self.trained_label_ids:
            return False
        trained = set(self.trained_label_ids)
        new = np.array([label_id not in trained for label_id in labels.label_ids], dtype=bool)
        # Copied here: the caller's ensemble is never touched by the thread.
        ensemble, rng = copy.deepcopy(self.ensemble), self.rng.spawn(1)[0]
        n_classes = self.config.n_classes

        def train() -> Retrained:
            return train_round(ensemble, labels, n_classes=n_classes, rng=rng, new=new)

        self._round = self._executor.submit(train)
        return True

    def finish(self, *, wait: bool) -> Retrained | None:
        """Swap a finished round's ensemble, labels and ids in and return the round; None if none
        is under way, or (not `wait`) it is still training. A round that failed raises here."""
        if self._round is None or (not wait and not self._round.done()):
            return None
        done, self._round = self._round.result(), None
        self.ensemble, self.labelled = done.ensemble, done.labels
        self.trained_label_ids = tuple(done.labels.label_ids)
        return done

    def log_round(self, session: Session, done: Retrained, *, step: int, unlabelled: Sequence[SegmentData]) -> None:
        """Log a finished round's `round_metrics` at `step`, held out on the caller's `unlabelled`."""
        values = round_metrics(done.ensemble, done.report, done.seconds, unlabelled)
        store.log_metrics(session, run_id=self.run_id, step=step, values=values)

    def close(self) -> None:
        """Wait for a round in flight (it is not swapped in); start no other."""
        self._executor.shutdown(wait=True, cancel_futures=True)
