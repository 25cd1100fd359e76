"""Synthetic teachers: oracle bins, each noise model at its stated rate, labelling through the API."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.models import Label
from app.settings import Settings
from research.teacher_ranges import segment_means
from research.teachers import (
    DEFAULT_RANGES,
    PreferenceNoise,
    PreferenceTeacher,
    RatingNoise,
    RatingRange,
    RatingTeacher,
    ScriptedRater,
    label_through_api,
    main,
    myopic_weights,
    oracle_rating,
    split_participant_url,
)
from tests.conftest import Study
from trainer import store
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData

N = 20_000  # samples for rate checks: a proportion's standard error is at most 0.0036


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


# --------------------------------------------------------------------------- deterministic oracle


def test_rating_bins_by_hand_with_segment_length_scaling() -> None:
    # Per step [-1, 3], 4 classes of width 1 per step; a 2-step segment is rated on [-2, 6].
    teacher = RatingTeacher(RatingRange(-1.0, 3.0))
    returns = np.array([-10.0, -2.0, -0.5, 0.0, 1.9, 2.0, 3.5, 4.0, 6.0, 100.0])
    expected = [0, 0, 0, 1, 1, 2, 2, 3, 3, 3]
    assert teacher.rate_returns(returns, 2, 4, rng()).tolist() == expected
    # The same segments as per-step rewards (each split evenly over its 2 steps).
    rewards = np.repeat(returns[:, None] / 2, 2, axis=1)
    assert teacher.rate(rewards, 4, rng()).tolist() == expected
    # 4 steps: [-4, 12] in bins of 4, so the same returns rate lower (3.5 was class 2).
    assert teacher.rate_returns(np.array([-1.0, 3.5, 7.0, 8.0]), 4, 4, rng()).tolist() == [0, 1, 2, 3]


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_rating_bins_for_each_class_count(n: int) -> None:
    # Range [0, n] per step: class i is [i, i + 1); boundaries go to the upper class.
    rating_range = RatingRange(0.0, float(n))
    inner = np.arange(n) + 0.5
    boundaries = np.arange(n + 1, dtype=float)
    assert oracle_rating(inner, 1, n, rating_range).tolist() == list(range(n))
    assert oracle_rating(boundaries, 1, n, rating_range).tolist() == list(range(n)) + [n - 1]
    assert oracle_rating(np.array([-1e6, -0.001, n + 0.001, 1e6]), 1, n, rating_range).tolist() == [0, 0, n - 1, n - 1]


def test_rate_one_segment_gives_a_scalar() -> None:
    answer = RatingTeacher(RatingRange(0.0, 1.0)).rate(np.full(50, 0.8), 2, rng())
    assert isinstance(answer, np.ndarray) and answer.shape == () and int(answer) == 1
    pair = PreferenceTeacher().prefer(np.zeros(5), np.ones(5), rng())
    assert isinstance(pair, np.ndarray) and pair.shape == () and float(pair) == 1.0


def test_preference_oracle_picks_the_larger_return() -> None:
    teacher = PreferenceTeacher()
    a = np.array([[1.0, 2.0], [0.0, 0.0], [1.0, 1.0]])
    b = np.array([[0.0, 2.0], [0.0, 0.1], [2.0, 0.0]])
    assert teacher.prefer(a, b, rng()).tolist() == [0.0, 1.0, 0.5]  # exact tie: 0.5
    assert teacher.prefer_returns(np.array([5.0, -1.0]), np.array([4.0, 3.0]), 50, rng()).tolist() == [0.0, 1.0]


def test_equal_threshold_is_per_step_and_inclusive() -> None:
    a, b = np.array([[1.0, 1.0]]), np.array([[1.25, 1.25]])  # per-step difference 0.25
    assert PreferenceTeacher(PreferenceNoise(equal_within=0.25)).prefer(a, b, rng()).tolist() == [0.5]
    assert PreferenceTeacher(PreferenceNoise(equal_within=0.125)).prefer(a, b, rng()).tolist() == [1.0]
    # Returns 50 and 62.5 over 50 steps are 0.25 per step apart.
    teacher = PreferenceTeacher(PreferenceNoise(equal_within=0.25))
    assert teacher.prefer_returns(np.array([50.0, 50.0]), np.array([62.5, 63.0]), 50, rng()).tolist() == [0.5, 1.0]


def test_preference_skip_needs_both_below() -> None:
    teacher = PreferenceTeacher(PreferenceNoise(skip_below=0.5))
    answers = teacher.prefer_returns(np.array([10.0, 10.0, 30.0]), np.array([20.0, 25.0, 20.0]), 50, rng())
    # Per step: (0.2, 0.4) both below -> skip; (0.2, 0.5) and (0.6, 0.4) -> answered.
    assert math.isnan(answers[0]) and answers[1:].tolist() == [1.0, 0.0]


def test_rating_skip_below_is_strict_and_per_step() -> None:
    teacher = RatingTeacher(RatingRange(0.0, 1.0), RatingNoise(skip_below=0.2))
    assert teacher.rate_returns(np.array([9.0, 10.0, 40.0]), 50, 2, rng()).tolist() == [-1, 0, 1]


# --------------------------------------------------------------------------- noise models


def test_rating_mistakes_answer_a_neighbour_at_the_stated_rate() -> None:
    teacher = RatingTeacher(RatingRange(0.0, 5.0), RatingNoise(mistake=0.2))
    middle = teacher.rate_returns(np.full(N, 2.5), 1, 5, rng(1))  # oracle: class 2
    assert set(np.unique(middle)) <= {1, 2, 3}
    assert np.mean(middle != 2) == pytest.approx(0.2, abs=0.015)
    assert np.mean(middle == 1) == pytest.approx(0.1, abs=0.015)
    assert np.mean(middle == 3) == pytest.approx(0.1, abs=0.015)
    # At the lowest class a step down is clipped: half the mistakes stay put.
    bottom = teacher.rate_returns(np.full(N, 0.5), 1, 5, rng(2))
    assert set(np.unique(bottom)) <= {0, 1}
    assert np.mean(bottom == 1) == pytest.approx(0.1, abs=0.015)


def test_preference_mistakes_flip_at_the_stated_rate() -> None:
    teacher = PreferenceTeacher(PreferenceNoise(mistake=0.1))
    answers = teacher.prefer_returns(np.full(N, 2.0), np.full(N, 1.0), 1, rng(3))
    assert set(np.unique(answers)) <= {0.0, 1.0}
    assert np.mean(answers == 1.0) == pytest.approx(0.1, abs=0.015)
    # "Equally good" is never flipped.
    tied = teacher.prefer_returns(np.ones(1000), np.ones(1000), 1, rng(3))
    assert np.all(tied == 0.5)


@pytest.mark.parametrize("delta", [-4.0, -2.0, -1.0, 0.0, 0.5, 1.0, 2.0, 4.0])
def test_stochastic_preference_follows_bradley_terry(delta: float) -> None:
    beta = 0.7
    teacher = PreferenceTeacher(PreferenceNoise(beta=beta))
    answers = teacher.prefer_returns(np.full(N, delta), np.zeros(N), 50, rng(4))
    expected = 1.0 / (1.0 + math.exp(-beta * delta))  # P(a ≻ b) = sigmoid(β (R_a − R_b))
    assert np.mean(answers == 0.0) == pytest.approx(expected, abs=0.015)


def q_by_hand(x: float, n: int, beta: float) -> np.ndarray:
    bounds = np.linspace(0.0, 1.0, n + 1)
    logits = -beta * (x - bounds[:-1]) * (x - bounds[1:])
    return np.exp(logits - logits.max()) / np.exp(logits - logits.max()).sum()


def test_stochastic_rating_samples_from_q_with_the_teachers_k() -> None:
    # n = 2, β = 8, x = 0.25: logits 0.5 and -1.5, so P(class 0) = sigmoid(2) = 0.881.
    teacher = RatingTeacher(RatingRange(0.0, 1.0), RatingNoise(beta=8.0))
    answers = teacher.rate_returns(np.full(N, 0.25), 1, 2, rng(5))
    assert np.mean(answers == 0) == pytest.approx(1 / (1 + math.exp(-2)), abs=0.015)
    # Midway between the two bins both classes are equally likely.
    assert np.mean(teacher.rate_returns(np.full(N, 0.5), 1, 2, rng(6)) == 0) == pytest.approx(0.5, abs=0.015)
    # n = 4 on a grid of x, including outside [lo, hi].
    teacher = RatingTeacher(RatingRange(0.0, 1.0), RatingNoise(beta=60.0))
    for x in [-0.2, 0.1, 0.3, 0.55, 0.9, 1.3]:
        answers = teacher.rate_returns(np.full(N, 10 * x), 10, 4, rng(7))
        observed = np.bincount(answers, minlength=4) / N
        np.testing.assert_allclose(observed, q_by_hand(x, 4, 60.0), atol=0.015)


def test_a_very_rational_stochastic_rater_is_the_oracle() -> None:
    returns = np.linspace(-0.5, 1.5, 101) + 0.003  # away from boundaries
    teacher = RatingTeacher(RatingRange(0.0, 1.0), RatingNoise(beta=1e6))
    assert teacher.rate_returns(returns, 1, 5, rng()).tolist() == oracle_rating(returns, 1, 5, RatingRange(0, 1)).tolist()


def test_myopic_weights_count_later_steps_more() -> None:
    np.testing.assert_allclose(myopic_weights(3, 0.5), [0.25, 0.5, 1.0])
    # Same return, the good part early or late: weighted per-step means 1/3 and 2/3.
    rating = RatingTeacher(RatingRange(0.0, 1.0), RatingNoise(myopic_gamma=0.5))
    assert rating.rate(np.array([[1.0, 0.0], [0.0, 1.0]]), 2, rng()).tolist() == [0, 1]
    assert RatingTeacher(RatingRange(0.0, 1.0)).rate(np.array([[1.0, 0.0], [0.0, 1.0]]), 2, rng()).tolist() == [1, 1]
    # a has the larger return (2 > 1.5) but b the later reward: 1.0 < 1.5 weighted.
    a, b = np.array([2.0, 0.0]), np.array([0.0, 1.5])
    assert float(PreferenceTeacher().prefer(a, b, rng())) == 0.0
    assert float(PreferenceTeacher(PreferenceNoise(myopic_gamma=0.5)).prefer(a, b, rng())) == 1.0
    with pytest.raises(ValueError, match="per-step rewards"):
        rating.rate_returns(np.array([1.0]), 2, 2, rng())


def test_skip_rates_on_a_uniform_distribution() -> None:
    means = rng(8).uniform(0.0, 1.0, size=(2, N))
    rating = RatingTeacher(RatingRange(0.0, 1.0), RatingNoise(skip_below=0.3))
    assert np.mean(rating.rate_returns(means[0] * 50, 50, 3, rng()) == -1) == pytest.approx(0.3, abs=0.015)
    preference = PreferenceTeacher(PreferenceNoise(skip_below=0.3))
    answers = preference.prefer_returns(means[0] * 50, means[1] * 50, 50, rng())
    assert np.mean(np.isnan(answers)) == pytest.approx(0.09, abs=0.01)  # both below: 0.3²


def test_same_seed_same_answers() -> None:
    rating = RatingTeacher(RatingRange(0.0, 1.0), RatingNoise(beta=30.0, mistake=0.2))
    preference = PreferenceTeacher(PreferenceNoise(beta=1.0, mistake=0.2))
    rewards = rng(9).normal(0.5, 0.3, size=(500, 10))
    first = rating.rate(rewards, 4, rng(42))
    assert np.array_equal(first, rating.rate(rewards, 4, rng(42)))
    assert not np.array_equal(first, rating.rate(rewards, 4, rng(43)))
    pairs = preference.prefer(rewards[:250], rewards[250:], rng(42))
    np.testing.assert_array_equal(pairs, preference.prefer(rewards[:250], rewards[250:], rng(42)))


def test_invalid_settings_are_refused() -> None:
    with pytest.raises(ValueError):
        RatingRange(1.0, 1.0)
    with pytest.raises(ValueError):
        RatingNoise(mistake=1.5)
    with pytest.raises(ValueError):
        PreferenceNoise(myopic_gamma=0.0)
    with pytest.raises(ValueError):
        oracle_rating(np.array([0.0]), 1, 1, RatingRange(0.0, 1.0))


def test_default_ranges_cover_the_five_envs_and_the_papers_tasks() -> None:
    assert set(DEFAULT_RANGES) == {
        "HalfCheetah-v5", "Walker2d-v5", "Hopper-v5", "Swimmer-v5", "Ant-v5",
        "dm_control/walker-walk-v0", "dm_control/quadruped-walk-v0",
    }


def test_deepmind_control_segments_rate_on_their_whole_possible_return() -> None:
    # The paper's rule: a 50-step segment can earn 0 to 50; n classes divide that evenly.
    walker = DEFAULT_RANGES["dm_control/walker-walk-v0"]
    returns = np.array([0.0, 9.99, 10.0, 24.9, 49.9, 50.0])
    assert oracle_rating(returns, 50, 5, walker).tolist() == [0, 0, 1, 2, 4, 4]
    assert oracle_rating(returns, 50, 2, walker).tolist() == [0, 0, 0, 0, 1, 1]


def test_range_measurement_cuts_segments_like_the_trainer() -> None:
    episodes = [(np.arange(12.0), True), (np.ones(7), True), (np.full(5, 2.0), False)]
    # k = 5: [0..4] [5..9], tail [10, 11] dropped (< 3 steps); the 7-step episode: one window and
    # a 2-step tail (dropped); the cut-off episode: one window.
    np.testing.assert_allclose(segment_means(episodes, 5, 3), [2.0, 7.0, 1.0, 2.0])
    np.testing.assert_allclose(segment_means(episodes, 5, 2), [2.0, 7.0, 10.5, 1.0, 1.0, 2.0])


# --------------------------------------------------------------------------- through the API

RANGE = RatingRange(0.0, 1.0)  # a 30-step segment: classes of 7.5 over [0, 30]


def add_queries_with_returns(
    session_factory: sessionmaker[Session], study: Study, segment: SegmentData, clip: EncodedClip, returns: list[float]
) -> list[int]:
    ids = []
    with session_factory() as session:
        for value in returns:
            seg = store.save_segment(session, run_id=study.run_id, segment=dataclasses.replace(segment, true_return=value))
            clip_row = store.save_clip(session, segment_id=seg.id, clip=clip)
            query = store.enqueue_query(session, run_id=study.run_id, kind="rating", clip_a_id=clip_row.id, score=0.0)
            ids.append(query.id)
        session.commit()
    return ids


def stored_ratings(session_factory: sessionmaker[Session]) -> dict[int, int | None]:
    with session_factory() as session:
        return {label.query_id: label.rating for label in session.scalars(select(Label))}


def test_labels_every_query_with_the_oracles_answer_then_stops_on_204(
    client: TestClient, study: Study, session_factory: sessionmaker[Session],
    real_segment: SegmentData, real_clip: EncodedClip,
) -> None:
    extra = add_queries_with_returns(session_factory, study, real_segment, real_clip, [-5.0, 10.0, 20.0, 40.0])
    stats = label_through_api(
        f"/p/{study.token}", session_factory, RatingTeacher(RANGE), rng=rng(), http=client
    )
    assert stats.stopped == "queue_empty" and stats.empty_polls == 1
    assert stats.labels == 9 and stats.skips == 0 and stats.retries == 0
    ratings = stored_ratings(session_factory)
    assert set(ratings) == set(study.query_ids) | set(extra)
    # The study's own five share one random-policy segment; the added ones are hand-placed.
    study_class = int(oracle_rating(np.array([real_segment.true_return]), 30, 4, RANGE)[0])
    assert [ratings[q] for q in study.query_ids] == [study_class] * 5
    assert [ratings[q] for q in extra] == [0, 1, 2, 3]
    assert stats.answers == ratings
    # Nothing left: the participant API agrees.
    assert client.get(f"/api/participant/{study.token}/next").status_code == 204


def test_max_labels_and_skips_through_the_api(
    client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    teacher = RatingTeacher(RANGE, RatingNoise(skip_below=1e9))  # skips everything
    stats = label_through_api(f"/p/{study.token}", session_factory, teacher, max_labels=3, rng=rng(), http=client)
    assert stats.stopped == "max_labels" and stats.skips == 3 and stats.labels == 0
    with session_factory() as session:
        labels = session.scalars(select(Label)).all()
    assert len(labels) == 3 and all(label.skipped and label.rating is None for label in labels)


class FlakyClient:
    """Forwards to the app, but loses the first label POST's response and answers the second with a 503."""

    def __init__(self, inner: TestClient) -> None:
        self.inner = inner
        self.posts: list[dict[str, Any]] = []

    def request(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        if method == "POST" and url.endswith("/labels"):
            self.posts.append(kwargs["json"])
            if len(self.posts) == 1:
                self.inner.request(method, url, **kwargs)  # stored, but the reply is lost
                raise httpx.ReadError("connection reset")
            if len(self.posts) == 3:
                return httpx.Response(503, headers={"Retry-After": "0"})
        return self.inner.request(method, url, **kwargs)


def test_a_post_is_retried_with_the_same_id_and_stored_once(
    client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    flaky = FlakyClient(client)
    stats = label_through_api(
        f"/p/{study.token}", session_factory, RatingTeacher(RANGE), max_labels=2, rng=rng(),
        http=flaky,  # type: ignore[arg-type]
    )
    assert stats.labels == 2 and stats.retries == 2
    ids = [post["id"] for post in flaky.posts]
    assert ids[0] == ids[1] and ids[2] == ids[3] and ids[0] != ids[2]
    assert len(stored_ratings(session_factory)) == 2


def test_preference_queries_are_answered_by_the_larger_true_return(
    client: TestClient, preference_study: Study, session_factory: sessionmaker[Session],
    real_segment: SegmentData, real_clip: EncodedClip,
) -> None:
    pairs = [(3.0, 8.0), (8.0, 3.0), (5.0, 5.0)]
    with session_factory() as session:
        extra = []
        for pair in pairs:
            clip_ids = []
            for value in pair:
                segment = dataclasses.replace(real_segment, true_return=value)
                seg = store.save_segment(session, run_id=preference_study.run_id, segment=segment)
                clip_ids.append(store.save_clip(session, segment_id=seg.id, clip=real_clip).id)
            query = store.enqueue_query(
                session, run_id=preference_study.run_id, kind="preference", clip_a_id=clip_ids[0],
                clip_b_id=clip_ids[1], score=0.0,
            )
            extra.append(query.id)
        session.commit()
    stats = label_through_api(
        f"/p/{preference_study.token}", session_factory, ScriptedRater(preference=PreferenceTeacher()),
        rng=rng(), http=client,
    )
    assert stats.stopped == "queue_empty" and stats.labels == 8
    with session_factory() as session:
        stored = {label.query_id: label.preference for label in session.scalars(select(Label))}
    # The fixture's pairs show one segment twice: equally good.
    assert [stored[q] for q in preference_study.query_ids] == [0.5] * 5
    assert [stored[q] for q in extra] == [1.0, 0.0, 0.5]


def test_a_teacher_for_the_other_kind_is_an_error(
    client: TestClient, preference_study: Study, session_factory: sessionmaker[Session]
) -> None:
    with pytest.raises(RuntimeError, match="no preference teacher"):
        label_through_api(f"/p/{preference_study.token}", session_factory, RatingTeacher(RANGE), rng=rng(), http=client)


def test_participant_url_is_split_into_base_and_token() -> None:
    assert split_participant_url("http://h:8000/p/abc") == ("http://h:8000", "abc")
    assert split_participant_url("https://x.org/rbrl/p/abc/") == ("https://x.org/rbrl", "abc")
    assert split_participant_url("/p/abc") == ("", "abc")
    with pytest.raises(ValueError):
        split_participant_url("http://h:8000/api/abc")


def test_command_line_labels_through_a_live_server(
    live_server: str, settings: Settings, study: Study, session_factory: sessionmaker[Session]
) -> None:
    argv = [
        "--participant-url", f"{live_server}/p/{study.token}", "--database-url", settings.database_url,
        "--range", "0", "1", "--max-labels", "3", "--seed", "1",
    ]
    assert main(argv) == 0
    assert len(stored_ratings(session_factory)) == 3


def test_a_teachers_consistency_is_measured_as_a_participants_is() -> None:
    """A noiseless teacher repeats itself exactly; mistakes lower its κ and agreement, by the
    same rule (app.raters.agreement) the dashboard applies to people."""
    from research.teachers import teacher_consistency

    returns = np.linspace(0.5, 49.5, 400)  # 50-step segments spread over RANGE
    exact = teacher_consistency(RatingTeacher(RANGE), returns, 50, rng(), n_classes=4)
    assert exact.pairs == 400 and exact.agreement == 1.0 and exact.kappa == pytest.approx(1.0)
    noisy = teacher_consistency(RatingTeacher(RANGE, RatingNoise(mistake=0.3)), returns, 50, rng(), n_classes=4)
    assert noisy.pairs == 400 and noisy.agreement is not None and noisy.kappa is not None
    # Each answer is off by one class with probability 0.3 (an end class has one neighbour, so
    # a mistake there can repeat the other answer): the two answers agree in 58–75 % of pairs.
    assert 0.5 < noisy.agreement < 0.8 and 0.5 < noisy.kappa < exact.kappa
    flips = teacher_consistency(
        PreferenceTeacher(PreferenceNoise(mistake=0.2)), returns, 50, rng(), returns_b=returns[::-1].copy()
    )
    # Flipped with probability 0.2 each time: the same side 0.2² + 0.8² = 68 % of the time.
    assert flips.kind == "preference" and 0.6 < (flips.agreement or 0) < 0.76


def test_a_scale_from_what_was_seen_spreads_segments_the_fixed_range_puts_in_one_class() -> None:
    rng = np.random.default_rng(0)
    per_step = np.linspace(1.0, 1.8, 5)  # all in class 3 of 6 on the symmetric HalfCheetah range
    segments = np.repeat(per_step[:, None], 50, axis=1)
    fixed = RatingTeacher(RatingRange(-5.819, 5.819))
    assert fixed.rate(segments, 6, rng).tolist() == [3, 3, 3, 3, 3]
    seen = RatingTeacher(RatingRange(-5.819, 5.819), RatingNoise(scale_window=10))
    assert seen.rate(segments, 6, rng).tolist() == [0, 1, 3, 4, 5]  # over [1.0, 1.8]: 0, .25, .5, .75, 1


def test_a_scale_from_what_was_seen_forgets_what_left_its_window() -> None:
    rng = np.random.default_rng(0)
    teacher = RatingTeacher(RatingRange(-5.819, 5.819), RatingNoise(scale_window=3))
    one = lambda value: np.full(50, value)  # noqa: E731
    assert int(teacher.rate(one(1.0), 4, rng)) == 2  # alone: the fixed range (1.0 is class 2 of 4)
    assert int(teacher.rate(one(2.0), 4, rng)) == 3  # the top of [1, 2]
    assert int(teacher.rate(one(3.0), 4, rng)) == 3  # the top of [1, 3]
    # 1.0 has left the window of three: 2.0 is now the bottom of [2, 3].
    assert int(teacher.rate(one(2.0), 4, rng)) == 0


def test_a_scale_window_needs_two_segments() -> None:
    with pytest.raises(ValueError, match="scale_window"):
        RatingNoise(scale_window=1)
