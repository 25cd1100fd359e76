"""The study's vocabulary: condition names and a condition's active time."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

import pytest

from app.vocabulary import ConditionState, active_time, condition_name

T0 = datetime(2024, 5, 1, 10, 0, tzinfo=timezone.utc)


def at(minute: float) -> datetime:
    return T0 + timedelta(minutes=minute)


def test_condition_names() -> None:
    assert condition_name("rating", 4) == "rating-4"
    assert condition_name("preference", None) == "preference"
    with pytest.raises(ValueError, match="number of classes"):
        condition_name("rating", None)
    with pytest.raises(ValueError, match="unknown feedback kind"):
        condition_name("ranking", None)


def window(started: float | None, ends: float | None, finished: float | None, now: float):  # type: ignore[no-untyped-def]
    return active_time(
        started_at=None if started is None else at(started), ends_at=None if ends is None else at(ends),
        finished_at=None if finished is None else at(finished), now=at(now),
    )


def test_state_and_window() -> None:
    assert window(None, None, None, 9).state is ConditionState.not_started
    running = window(0, 10, None, 4)
    assert (running.state, running.minutes, running.labels_per_minute(2)) == (ConditionState.labelling, 4.0, 0.5)
    assert window(0, 10, None, 10).state is ConditionState.time_up  # the end itself is past
    assert window(0, None, 2, 20).state is ConditionState.finished


def test_final_labels_per_minute() -> None:
    def rate(labels: int, *args: float | None) -> float | None:
        return window(*args).final_labels_per_minute(labels)

    assert rate(5, None, None, None, 9) is None  # not started
    assert rate(5, 0, None, None, 9) is None  # untimed, running
    assert rate(5, 0, 10, None, 9) is None  # running
    assert rate(5, 0, 10, None, 10) == 0.5  # time ran out
    assert rate(5, 0, 10, 12, 20) == 0.5  # left after the end
    assert rate(5, 0, None, 2, 20) == 2.5  # untimed, finished
    assert rate(0, 0, 10, 10, 20) == 0.0
    assert rate(3, 0, 0, 0, 20) is None  # no time passed
