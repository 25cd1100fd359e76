"""Query selection by ensemble disagreement and uniformly at random."""

import numpy as np
import pytest

from trainer.rl.selection import preference_disagreement, rating_disagreement, select_top, select_uniform


def test_rating_disagreement_is_the_std_over_members():
    member_returns = np.array([[1.0, 2.0, 3.0], [1.0, 4.0, 3.0]])
    # Column 1: values 2 and 4, mean 3, population std 1.
    np.testing.assert_allclose(rating_disagreement(member_returns), [0.0, 1.0, 0.0])


def test_rating_disagreement_is_zero_when_members_agree():
    returns = np.random.default_rng(0).normal(size=5)
    np.testing.assert_array_equal(rating_disagreement(np.stack([returns] * 3)), np.zeros(5))


def test_preference_disagreement_is_the_std_of_p_a_better():
    # Member 0: equal returns -> P = .5. Member 1: R̂_b − R̂_a = ln 3 -> P = 1 / (1 + 3) = .25.
    a = np.array([[0.0], [0.0]])
    b = np.array([[0.0], [np.log(3.0)]])
    np.testing.assert_allclose(preference_disagreement(a, b), [0.125])


def test_preference_disagreement_is_zero_when_members_agree():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=4), rng.normal(size=4)
    disagreement = preference_disagreement(np.stack([a] * 3), np.stack([b] * 3))
    np.testing.assert_allclose(disagreement, np.zeros(4), atol=1e-12)


def test_preference_disagreement_is_finite_for_huge_gaps():
    a = np.array([[1e6], [-1e6]])
    b = np.zeros((2, 1))
    np.testing.assert_allclose(preference_disagreement(a, b), [0.5])


def test_select_top_picks_the_segments_members_disagree_on_most():
    member_returns = np.array(
        [
            [0.0, 5.0, 1.0, 2.0, -3.0],
            [0.0, 1.0, 1.0, 2.5, 3.0],
            [0.0, 3.0, 1.0, 2.0, 0.0],
        ]
    )
    # Spreads: none, 4 apart, none, .5 apart, 6 apart.
    picked = select_top(rating_disagreement(member_returns), 2)
    np.testing.assert_array_equal(picked, [4, 1])


def test_select_top_orders_highest_first_and_keeps_ties_in_index_order():
    np.testing.assert_array_equal(select_top(np.array([0.2, 0.9, 0.5, 0.9, 0.1]), 4), [1, 3, 2, 0])


def test_select_top_returns_at_most_all_candidates():
    np.testing.assert_array_equal(select_top(np.array([1.0, 3.0]), 5), [1, 0])
    assert select_top(np.array([1.0, 3.0]), 0).shape == (0,)
    with pytest.raises(ValueError):
        select_top(np.array([1.0]), -1)


def test_select_uniform_draws_distinct_candidates_reproducibly():
    picked = select_uniform(100, 10, np.random.default_rng(0))
    assert picked.shape == (10,) and len(set(picked.tolist())) == 10
    assert np.all((picked >= 0) & (picked < 100))
    np.testing.assert_array_equal(picked, select_uniform(100, 10, np.random.default_rng(0)))
    assert sorted(select_uniform(3, 10, np.random.default_rng(0)).tolist()) == [0, 1, 2]


def test_select_uniform_covers_the_pool():
    rng = np.random.default_rng(2)
    counts = np.bincount(np.concatenate([select_uniform(10, 3, rng) for _ in range(2000)]), minlength=10)
    # Each candidate is picked with probability 3/10 per draw: 600 expected, std ≈ 20.
    assert np.all(np.abs(counts - 600) < 100)


def test_preference_entropy_is_highest_for_pairs_the_model_cannot_tell_apart() -> None:
    from trainer.rl.selection import preference_entropy

    a = np.array([[0.0, 5.0, 1.0], [0.0, 5.0, -1.0]])
    b = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    h = preference_entropy(a, b)
    assert h[0] == pytest.approx(np.log(2))  # P = 0.5 for every member
    assert h[1] < 0.1  # every member sure a is better
    # Members that disagree (P 0.73 vs 0.27) average to 0.5: maximal entropy too.
    assert h[2] == pytest.approx(np.log(2))


def test_rating_entropy_is_highest_between_class_boundaries() -> None:
    from trainer.rl.selection import rating_entropy

    labelled = np.array([[0.0, 1.0, 9.0, 10.0]])  # two classes: 0, 0, 1, 1
    ratings = np.array([0, 0, 1, 1])
    candidates = np.array([[0.5, 5.0, 9.5]])  # deep in class 0, on the boundary, deep in class 1
    h = rating_entropy(candidates, labelled, ratings, n_classes=2, k=30.0)
    assert h[1] > h[0] and h[1] > h[2]
    assert h[1] == pytest.approx(np.log(2), abs=1e-6)


def test_class_balanced_selection_asks_about_every_predicted_class_before_any_twice() -> None:
    from trainer.rl.selection import select_class_balanced

    scores = np.array([9.0, 8.0, 7.0, 1.0, 2.0, 0.5])
    classes = np.array([1, 1, 1, 0, 2, 2])
    # Plain top-3 would be all class 1; balanced takes each class's best, best class first.
    assert select_top(scores, 3).tolist() == [0, 1, 2]
    assert select_class_balanced(scores, classes, 3).tolist() == [0, 4, 3]
    # Then the second turn, again best first; classes that run out drop out.
    assert select_class_balanced(scores, classes, 6).tolist() == [0, 4, 3, 1, 5, 2]
    assert select_class_balanced(scores, classes, 10).tolist() == [0, 4, 3, 1, 5, 2]
    assert select_class_balanced(scores, np.zeros(6, dtype=int), 2).tolist() == [0, 1]  # one class: top-n
    with pytest.raises(ValueError):
        select_class_balanced(scores, classes[:3], 2)


def test_class_probabilities_place_candidates_in_the_labels_classes() -> None:
    from trainer.rl.selection import class_probabilities

    labelled = np.array([[0.0, 1.0, 9.0, 10.0]])
    q = class_probabilities(np.array([[0.5, 9.5]]), labelled, np.array([0, 0, 1, 1]), n_classes=2)
    assert q.shape == (2, 2) and np.allclose(q.sum(axis=1), 1.0)
    assert q.argmax(axis=1).tolist() == [0, 1]
