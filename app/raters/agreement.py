"""Test–retest agreement of one rater: the same clip(s) answered twice.

The one definition of rater consistency, for the dashboard, `consistency.csv` and the research
harness (which can measure its synthetic teachers the same way). Plain Python: no database.

Ratings: quadratic-weighted Cohen's kappa between the first and the repeated answer, over the
run's classes (a disagreement by k classes weighs k²), and the share of exact repeats.
Kappa is undefined (None) when chance agreement is perfect: both answers always in one and
the same class — the rater was consistent, but there is no spread to tell it from luck.

Preferences: the share of *decisive* pairs (both answers pick a side) that pick the same side.
Ties ("equally good") and "can't tell" are counted apart, not in that share: a pair with a
"can't tell" answer counts under `cant_tell`; else a pair with an "equal" answer under `ties`;
`ties_repeated` and `cant_tell_repeated` count the pairs where both answers were that.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

# A rating is a class index (0 = worst); a preference 0.0 (first better), 1.0 (second), 0.5
# (equal) or None (can't tell).
Answer = int | float | None
PREFERENCE_ANSWERS = (0.0, 0.5, 1.0, None)


@dataclass(frozen=True)
class Agreement:
    """One rater's test–retest agreement in one condition."""

    kind: Literal["rating", "preference"]
    pairs: int  # repeats compared with the answer they repeat
    agreement: float | None  # ratings: exact repeats / pairs; preferences: same side / decisive pairs
    kappa: float | None = None  # ratings only: quadratic-weighted Cohen's kappa
    decisive: int | None = None  # preferences only: pairs where both answers pick a side
    ties: int | None = None  # preferences only: pairs with an "equal" answer (no "can't tell")
    ties_repeated: int | None = None  # ... of which both answers were "equal"
    cant_tell: int | None = None  # preferences only: pairs with a "can't tell" answer
    cant_tell_repeated: int | None = None  # ... of which both were "can't tell"


def quadratic_weighted_kappa(pairs: list[tuple[int, int]], n_classes: int) -> float | None:
    """Cohen's kappa with quadratic weights w_ij = (i - j)² / (K - 1)²: 1 - Σ w·O / Σ w·E, with O
    the observed joint shares and E the product of the two answers' marginal shares. None when
    there are no pairs or Σ w·E is 0 (both answers always the same single class)."""
    n = len(pairs)
    if n == 0:
        return None
    first = [0] * n_classes
    second = [0] * n_classes
    observed = 0.0
    for a, b in pairs:
        first[a] += 1
        second[b] += 1
        observed += (a - b) ** 2
    expected = sum(first[i] * second[j] * (i - j) ** 2 for i in range(n_classes) for j in range(n_classes)) / n
    # The common factor 1 / (n (K - 1)²) cancels in the ratio.
    if expected == 0:
        return None
    return 1.0 - observed / expected


def retest_agreement(
    kind: Literal["rating", "preference"], pairs: Iterable[tuple[Answer, Answer]], *, n_classes: int | None = None
) -> Agreement:
    """Agreement between first answers and their repeats: (first, repeat) pairs of one rater in
    one condition. Ratings need `n_classes`; a value outside the kind's answers is a ValueError."""
    pairs = list(pairs)
    if kind == "rating":
        if n_classes is None or n_classes < 2:
            raise ValueError("ratings need n_classes (2 or more)")
        ratings: list[tuple[int, int]] = []
        for a, b in pairs:
            for value in (a, b):
                if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < n_classes:
                    raise ValueError(f"a rating is a class index in 0..{n_classes - 1}, not {value!r}")
            ratings.append((int(a), int(b)))  # type: ignore[arg-type]
        same = sum(1 for a, b in ratings if a == b)
        return Agreement(
            kind="rating",
            pairs=len(ratings),
            agreement=same / len(ratings) if ratings else None,
            kappa=quadratic_weighted_kappa(ratings, n_classes),
        )
    if kind != "preference":
        raise ValueError(f"unknown kind {kind!r}: 'rating' or 'preference'")
    decisive = same_side = ties = ties_repeated = cant_tell = cant_tell_repeated = 0
    for a, b in pairs:
        for value in (a, b):
            if value not in PREFERENCE_ANSWERS or isinstance(value, bool):
                raise ValueError(f"a preference is 0, 1, 0.5 or None (can't tell), not {value!r}")
        if a is None or b is None:
            cant_tell += 1
            cant_tell_repeated += int(a is None and b is None)
        elif a == 0.5 or b == 0.5:
            ties += 1
            ties_repeated += int(a == b)
        else:
            decisive += 1
            same_side += int(a == b)
    return Agreement(
        kind="preference",
        pairs=len(pairs),
        agreement=same_side / decisive if decisive else None,
        decisive=decisive,
        ties=ties,
        ties_repeated=ties_repeated,
        cant_tell=cant_tell,
        cant_tell_repeated=cant_tell_repeated,
    )
