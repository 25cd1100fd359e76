"""The study's vocabulary: the one definition of each rule that decides what a researcher reads.

The web app, the command line, the export and the trainer all import these, so the
participant's counter, the dashboard, `sessions.csv`, `status` and the reward model can never
count differently (docs/study-protocol.md describes the quantities):

- `FeedbackKind` and `condition_name`: a condition's kind and its short name (`rating-4`,
  `preference`);
- which labels count: `given`, `skips`, `answered`, `practice_answers`, `undone`,
  `trainable`, `attention_answers` (SQL predicates on `Label`) and `count_given` /
  `count_skips` (sums to use with `answered()`); answers to attention checks are none of
  the others;
- `ConditionState` and `active_time`: a condition's state and active window (the time a clip was
  on offer), and labels per minute over it; `EarlyEnd`: why a timed condition was cut short;
- `MetricName`: the metrics the trainer logs and the dashboard, export and plots read;
- defaults shared by the form, the demo and the trainer (`DEFAULT_SEGMENT_SECONDS`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Final

from sqlalchemy import ColumnElement, case, func

from app.models import Label

# --- feedback kinds and condition names --------------------------------------------------------


class FeedbackKind(str, enum.Enum):
    """A condition's kind of feedback: rate one clip, or compare two (the PbRL baseline)."""

    rating = "rating"
    preference = "preference"


RATING: Final = FeedbackKind.rating.value
PREFERENCE: Final = FeedbackKind.preference.value


def condition_name(kind: str, n_classes: int | None) -> str:
    """A condition's short name: `rating-4` for rating with 4 classes, `preference`.

    The same name everywhere: the experiment page, the dashboard, the export, the command line,
    the questionnaires' condition choices, and the research harness's result files.
    """
    if kind == RATING:
        if n_classes is None:
            raise ValueError("a rating condition needs its number of classes")
        return f"{RATING}-{n_classes}"
    if kind == PREFERENCE:
        return PREFERENCE
    raise ValueError(f"unknown feedback kind {kind!r}; use {RATING!r} or {PREFERENCE!r}")


# --- which labels count ----------------------------------------------------------------------
# A label is never deleted: an undo sets `undone_at`. Practice labels go to the condition's run
# with `practice` set; a skip is a label with `skipped` set and no answer.


def undone() -> ColumnElement[bool]:
    """Labels taken back by an undo (kept, never counted or trained on)."""
    return Label.undone_at.is_not(None)


def answered(*, practice: bool = False) -> tuple[ColumnElement[bool], ...]:
    """Answers that stand, skips included: not undone, in the practice round or not, and not
    the answer to an attention check (those are `attention_answers()`, never labels).
    Sum `count_given()` and `count_skips()` over these to get both numbers in one query."""
    return (Label.undone_at.is_(None), Label.practice.is_(practice), Label.attention_check.is_(False))


def attention_answers() -> tuple[ColumnElement[bool], ...]:
    """Answers to attention checks that stand, skips included (a skip does not pass): what a
    participant's pass rate is over (app.raters.attention). Never given, skips or trainable."""
    return (Label.undone_at.is_(None), Label.practice.is_(False), Label.attention_check.is_(True))


def given(*, practice: bool = False) -> tuple[ColumnElement[bool], ...]:
    """Labels given for real: not undone, not skipped, and (by default) not practice.

    What the participant's "Labels given" counter shows (with `practice=True` in the practice
    round), and every researcher's figure of labels: dashboard, experiment page, `status`,
    `participants list`, `sessions.csv` and `runs.csv`.
    """
    return (*answered(practice=practice), Label.skipped.is_(False))


def skips() -> tuple[ColumnElement[bool], ...]:
    """Skips that stand, outside the practice round: counted apart from labels."""
    return (*answered(), Label.skipped.is_(True))


def practice_answers() -> tuple[ColumnElement[bool], ...]:
    """Practice answers that stand, skips included: they use up the practice round."""
    return answered(practice=True)


def trainable() -> tuple[ColumnElement[bool], ...]:
    """Labels the reward model trains on: given for real, and not "can't tell"."""
    return (*given(), Label.cant_tell.is_(False))


def count_given() -> ColumnElement[int]:
    """Among `answered()` rows: how many are labels (not skips)."""
    return func.coalesce(func.sum(case((Label.skipped.is_(False), 1), else_=0)), 0)


def count_skips() -> ColumnElement[int]:
    """Among `answered()` rows: how many are skips."""
    return func.coalesce(func.sum(case((Label.skipped.is_(True), 1), else_=0)), 0)


# --- a condition's state and active time -----------------------------------------------------


class ConditionState(str, enum.Enum):
    """Where one participant is with one condition."""

    not_started = "not started"
    labelling = "labelling"
    time_up = "time up"  # its time ran out; the participant has not moved on yet
    finished = "finished"  # the participant moved on


class EarlyEnd(str, enum.Enum):
    """Why a timed condition ended before its time (Assignment.ended_early; None: it ran its time,
    or it is still going on). Set where it ends (app.participants.clock.cut_short): a `run_*` cause
    when its run had ended with no clip left for them (clock.end_dry, at their next request for
    one), `turned_away` when they were sent away over capacity (app.enrolment.service),
    `archived` when a researcher archived the experiment anyway while it went on (app.runs.service). A
    condition that stands still for want of clips (no worker yet, a worker lost, a run paused) has
    not ended: its clock waits, and it gets its time once clips come."""

    run_done = "run_done"  # its run was done: its steps spent and nobody left needing its clips
    run_failed = "run_failed"  # its run failed (its error is on the run's page and in runs.csv)
    run_stopped = "run_stopped"  # a researcher stopped its run
    turned_away = "turned_away"  # the participant waited too long for a first clip (app.participants.admission)
    archived = "archived"  # a researcher archived the experiment anyway, with the condition going on (app.runs.service)

    @property
    def description(self) -> str:
        """What the dashboard says, after "cut short: "."""
        return _EARLY_END_DESCRIPTIONS[self]


_EARLY_END_DESCRIPTIONS: Final = {
    EarlyEnd.run_done: "its run had finished, with no clip left for them",
    EarlyEnd.run_failed: "its run failed",
    EarlyEnd.run_stopped: "a researcher stopped its run",
    EarlyEnd.turned_away: "turned away, no clip within the longest wait",
    EarlyEnd.archived: "the experiment was archived while it went on",
}


@dataclass(frozen=True)
class ActiveTime:
    """A condition's active window: from its start to the earliest of now, its end (if timed)
    and its finish (when the participant moved on), less the time it stood still with no clip
    on offer (its pauses): the clock counts only time with a clip on offer."""

    state: ConditionState
    started_at: datetime | None
    until: datetime | None  # None while not started
    minutes: float  # active minutes: the window less its pauses
    paused_minutes: float = 0.0  # pauses within the window, the one going on included
    paused: bool = False  # standing still now, for want of clips

    @property
    def over(self) -> bool:
        """The window is closed: labels per minute can no longer change."""
        return self.state in (ConditionState.time_up, ConditionState.finished)

    def labels_per_minute(self, labels: int) -> float | None:
        """Labels over the active minutes so far; None while no time has passed."""
        return labels / self.minutes if self.minutes > 0 else None

    def final_labels_per_minute(self, labels: int) -> float | None:
        """Labels per minute once the window is closed (what the export records); None before."""
        return self.labels_per_minute(labels) if self.over else None


def current_end(ends_at: datetime | None, paused_since: datetime | None, now: datetime) -> datetime | None:
    """A timed condition's end as of now: the stored end (finished pauses already moved it on)
    plus the pause going on, if any; the clock stands still while no clip is on offer."""
    if ends_at is None or paused_since is None:
        return ends_at
    return ends_at + max(timedelta(0), now - paused_since)


def active_time(
    *,
    started_at: datetime | None,
    ends_at: datetime | None,
    finished_at: datetime | None,
    now: datetime,
    paused_s: float = 0.0,
    paused_since: datetime | None = None,
) -> ActiveTime:
    """The one rule for a condition's state and active window (dashboard, export, pages).

    `paused_s` are the finished pauses (each moved `ends_at` on by its length) and
    `paused_since` the start of the one going on (app.participants.labelling pauses and resumes).
    """
    if started_at is None:
        return ActiveTime(ConditionState.not_started, None, None, 0.0)
    end = current_end(ends_at, paused_since if finished_at is None else None, now)
    if finished_at is not None:
        state = ConditionState.finished
    elif end is not None and now >= end:
        state = ConditionState.time_up
    else:
        state = ConditionState.labelling
    until = min(t for t in (now, end, finished_at) if t is not None)
    ongoing = max(0.0, (until - paused_since).total_seconds()) if paused_since is not None else 0.0
    paused = paused_s + ongoing
    minutes = max(0.0, ((until - started_at).total_seconds() - paused) / 60)
    return ActiveTime(
        state, started_at, until, minutes, paused / 60, paused_since is not None and state is ConditionState.labelling
    )


# --- metric names ----------------------------------------------------------------------------


class MetricName:
    """The `Metric.name`s the trainer logs (trainer/worker.py) and the dashboard, export and plots
    read. Plain strings, so they bind as text on every database driver."""

    ENV_STEPS: Final = "env_steps"
    TRUE_EPISODE_RETURN: Final = "true_episode_return"  # the env's own return: ground truth
    EPISODE_LENGTH: Final = "episode_length"
    REWARD_LOSS: Final = "reward_loss"
    REWARD_ACCURACY: Final = "reward_accuracy"
    LABELS_USED: Final = "labels_used"  # labels the newest reward model trained on
    REWARD_TRAIN_SECONDS: Final = "reward_train_seconds"
    # Per rollout: the mean env return of the episodes that ended in it, and how many did.
    ROLLOUT_TRUE_RETURN: Final = "rollout_true_return"
    ROLLOUT_EPISODES: Final = "rollout_episodes"
    # After each retraining: Spearman of predicted vs true return over unlabelled candidates.
    REWARD_SPEARMAN: Final = "reward_spearman"


# The reward model's metrics, as the dashboard's plot shows them.
REWARD_METRICS: Final = (MetricName.REWARD_ACCURACY, MetricName.REWARD_LOSS, MetricName.LABELS_USED)

# --- defaults --------------------------------------------------------------------------------

DEFAULT_SEGMENT_SECONDS: Final = 1.5  # seconds of simulated time per clip (the paper's clips)
