"""app.raters.agreement: test–retest agreement against values worked out by hand."""

from __future__ import annotations

import pytest

from app.raters.agreement import quadratic_weighted_kappa, retest_agreement


def test_kappa_of_four_classes_by_hand() -> None:
    # First answers 0,1,2,3; repeats 0,1,3,3. Weights (i-j)²/9. Observed: one pair off by one
    # class, Σ w·O = (1/4)(1/9) = 1/36. Marginals a = (¼,¼,¼,¼), b = (¼,¼,0,½); for each repeat
    # class j, Σ_i (i-j)² = 14, 6, 6, 14, so Σ w·E = ¼ (¼·14 + ¼·6 + 0·6 + ½·14) / 9 = 1/3.
    # kappa = 1 - (1/36) / (1/3) = 11/12.
    result = retest_agreement("rating", [(0, 0), (1, 1), (2, 3), (3, 3)], n_classes=4)
    assert result.pairs == 4
    assert result.agreement == pytest.approx(3 / 4)
    assert result.kappa == pytest.approx(11 / 12)
    assert result.decisive is None and result.ties is None and result.cant_tell is None


def test_kappa_of_perfect_and_of_opposite_answers() -> None:
    assert retest_agreement("rating", [(0, 0), (1, 1), (3, 3)], n_classes=4).kappa == pytest.approx(1.0)
    # Two classes, every repeat flipped: Σ w·O = 1, marginals ½/½ so Σ w·E = ½: kappa = 1 - 2.
    flipped = retest_agreement("rating", [(0, 1), (1, 0)], n_classes=2)
    assert flipped.kappa == pytest.approx(-1.0) and flipped.agreement == 0.0


def test_a_rater_who_gave_one_class_only() -> None:
    # Always "good" (2), first and repeat: agreement is perfect, but chance agreement is
    # perfect too (Σ w·E = 0), so kappa is undefined rather than 1 or 0.
    same = retest_agreement("rating", [(2, 2), (2, 2), (2, 2)], n_classes=4)
    assert same.pairs == 3 and same.agreement == 1.0 and same.kappa is None
    # One class at first, another on one repeat: a = (0,0,1,0), b = (0,0,½,½); Σ w·O = ½·1/9
    # and Σ w·E = 1·(½·0 + ½·1/9): no better than chance, kappa = 0.
    drifted = retest_agreement("rating", [(2, 2), (2, 3)], n_classes=4)
    assert drifted.agreement == 0.5 and drifted.kappa == pytest.approx(0.0)


def test_kappa_weighs_a_far_miss_more_than_a_near_one() -> None:
    near = quadratic_weighted_kappa([(0, 0), (1, 1), (2, 2), (3, 2)], 4)
    far = quadratic_weighted_kappa([(0, 0), (1, 1), (2, 2), (3, 0)], 4)
    assert near is not None and far is not None and far < near


def test_no_pairs_yet() -> None:
    rating = retest_agreement("rating", [], n_classes=3)
    assert rating.pairs == 0 and rating.agreement is None and rating.kappa is None
    preference = retest_agreement("preference", [])
    assert preference.pairs == 0 and preference.agreement is None and preference.decisive == 0


def test_preferences_count_ties_and_cant_tell_apart() -> None:
    pairs = [
        (0.0, 0.0), (1.0, 1.0), (0.0, 1.0),  # decisive: 2 of 3 pick the same side
        (0.5, 0.5), (0.5, 1.0),  # ties: one repeated
        (None, None), (None, 0.5), (1.0, None),  # can't tell (before ties): one repeated
    ]  # fmt: skip
    result = retest_agreement("preference", pairs)
    assert result.pairs == 8
    assert result.decisive == 3 and result.agreement == pytest.approx(2 / 3)
    assert result.ties == 2 and result.ties_repeated == 1
    assert result.cant_tell == 3 and result.cant_tell_repeated == 1
    assert result.kappa is None


def test_only_ties_leave_the_agreement_undefined() -> None:
    result = retest_agreement("preference", [(0.5, 0.5), (0.5, 0.0)])
    assert result.agreement is None and result.ties == 2 and result.decisive == 0


@pytest.mark.parametrize(
    ("kind", "pairs", "n_classes"),
    [
        ("rating", [(0, 4)], 4),  # beyond the classes
        ("rating", [(0, -1)], 4),
        ("rating", [(0.0, 1)], 4),  # a preference value in a rating
        ("rating", [(0, None)], 4),
        ("rating", [(0, 1)], None),  # no number of classes
        ("preference", [(0.25, 1.0)], None),
        ("preference", [(True, 1.0)], None),
        ("ranking", [(0, 1)], None),
    ],
)
def test_bad_answers_are_refused(kind: str, pairs: list, n_classes: int | None) -> None:
    with pytest.raises(ValueError):
        retest_agreement(kind, pairs, n_classes=n_classes)  # type: ignore[arg-type]
