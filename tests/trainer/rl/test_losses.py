"""RbRL rating loss and the preference baseline, against values worked out by hand."""

import math

import pytest
import torch

from trainer.rl.losses import (
    normalize_returns,
    preference_loss,
    preference_probabilities,
    rating_boundaries,
    rating_logits,
    rating_loss,
    rating_probabilities,
)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Intra-op threads only slow down tensors this small (ten times, on a busy 2-core box)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def t(values, dtype=torch.float64):
    return torch.tensor(values, dtype=dtype)


def labels(values):
    return torch.tensor(values, dtype=torch.long)


# ------------------------------------------------------------------ normalisation


def test_normalize_returns_maps_min_to_0_and_max_to_1():
    assert torch.allclose(normalize_returns(t([1.0, 3.0, 2.0, 5.0])), t([0.0, 0.5, 0.25, 1.0]))


def test_normalize_returns_of_constant_returns_is_zero():
    assert torch.equal(normalize_returns(t([2.0, 2.0, 2.0])), t([0.0, 0.0, 0.0]))


def test_normalize_returns_gradient_flows_through_min_and_max():
    returns = t([1.0, 3.0, 2.0, 5.0]).requires_grad_()
    (grad,) = torch.autograd.grad(normalize_returns(returns)[1], returns)
    # R̃_1 = (R_1 − R_0) / (R_3 − R_0) = 2 / 4, so
    # ∂/∂R_0 = (−4 + 2) / 16, ∂/∂R_1 = 1 / 4, ∂/∂R_2 = 0, ∂/∂R_3 = −2 / 16.
    assert torch.allclose(grad, t([-0.125, 0.25, 0.0, -0.125]))


# --------------------------------------------------------------------- boundaries


@pytest.mark.parametrize(
    ("normalized", "ratings", "n_classes", "expected"),
    [
        # sorted s = 0, .25, .5, 1; c_1 = 2 -> (s_2 + s_3) / 2
        ([0.0, 0.5, 0.25, 1.0], [0, 1, 0, 1], 2, [0.0, 0.375, 1.0]),
        # sorted s = 0, .25, .5, .75, 1; c_1 = 2, c_2 = 3
        ([0.0, 0.5, 0.25, 0.75, 1.0], [0, 1, 0, 2, 2], 3, [0.0, 0.375, 0.625, 1.0]),
        # empty first class: c_1 = 0 -> 0
        ([0.0, 0.25, 0.5, 1.0], [1, 1, 2, 2], 3, [0.0, 0.0, 0.375, 1.0]),
        # empty middle class: c_1 = c_2 = 2 -> zero-width interval
        ([0.0, 0.25, 0.5, 1.0], [0, 0, 2, 2], 3, [0.0, 0.375, 0.375, 1.0]),
        # empty last class: c_2 = l -> 1
        ([0.0, 0.25, 0.5, 1.0], [0, 0, 1, 1], 3, [0.0, 0.375, 1.0, 1.0]),
        # all labels in class 1 of 4: class 1 spans [0, 1]
        ([0.0, 0.25, 0.5, 1.0], [1, 1, 1, 1], 4, [0.0, 0.0, 1.0, 1.0, 1.0]),
        # ties: sorted s = 0, 0, 1, 1; c_1 = 2 -> (0 + 1) / 2
        ([0.0, 1.0, 0.0, 1.0], [0, 0, 1, 1], 2, [0.0, 0.5, 1.0]),
        # a batch of one
        ([0.0], [1], 3, [0.0, 0.0, 1.0, 1.0]),
    ],
)
def test_rating_boundaries_hand_computed(normalized, ratings, n_classes, expected):
    boundaries = rating_boundaries(t(normalized), labels(ratings), n_classes)
    assert boundaries.shape == (n_classes + 1,)
    assert torch.allclose(boundaries, t(expected))


def test_rating_boundaries_do_not_depend_on_input_order():
    normalized = t([0.0, 0.5, 0.25, 0.75, 1.0])
    ratings = labels([0, 1, 0, 2, 2])
    order = torch.tensor([3, 0, 4, 2, 1])
    assert torch.equal(
        rating_boundaries(normalized, ratings, 3), rating_boundaries(normalized[order], ratings[order], 3)
    )


def test_rating_boundaries_have_no_grad():
    normalized = normalize_returns(t([1.0, 3.0, 2.0, 5.0]).requires_grad_())
    assert normalized.requires_grad
    assert not rating_boundaries(normalized, labels([0, 1, 0, 1]), 2).requires_grad


@pytest.mark.parametrize("bad", [[0, 2], [-1, 0]])
def test_rating_boundaries_reject_classes_out_of_range(bad):
    with pytest.raises(ValueError):
        rating_boundaries(t([0.0, 1.0]), labels(bad), 2)


@pytest.mark.parametrize("n_classes", range(2, 9))
def test_every_segment_is_most_likely_its_class_when_returns_are_ordered_like_labels(n_classes):
    """The paper's guarantee: with distinct returns, k_i segments fall in class i."""
    gen = torch.Generator().manual_seed(n_classes)
    counts = torch.randint(1, 5, (n_classes,), generator=gen)
    ratings = torch.repeat_interleave(torch.arange(n_classes), counts)
    returns = torch.sort(torch.rand(len(ratings), generator=gen, dtype=torch.float64) * 10).values
    normalized = normalize_returns(returns)
    boundaries = rating_boundaries(normalized, ratings, n_classes)

    assert boundaries[0] == 0 and boundaries[-1] == 1
    assert torch.all(boundaries[1:] >= boundaries[:-1])
    for i in range(1, n_classes):
        # R̄_i lies strictly between the top of class i−1 and the bottom of class i.
        assert normalized[ratings == i - 1].max() < boundaries[i] < normalized[ratings == i].min()
    probabilities = rating_probabilities(normalized, boundaries)
    assert torch.equal(probabilities.argmax(dim=1), ratings)


# ------------------------------------------------------------------ probabilities


def test_rating_probabilities_hand_computed():
    boundaries = t([0.0, 0.5, 1.0])
    # R̃ = .5 sits on the boundary: both logits are 0.
    # R̃ = .25: logits −30(.25)(−.25) = 1.875 and −30(−.25)(−.75) = −5.625.
    q = rating_probabilities(t([0.5, 0.25]), boundaries, k=30.0)
    assert torch.allclose(q[0], t([0.5, 0.5]))
    assert torch.allclose(q[1], t([1 / (1 + math.exp(-7.5)), 1 - 1 / (1 + math.exp(-7.5))]))


def test_rating_probabilities_peak_in_the_middle_of_each_class():
    # The paper's appendix figure: n = 5, boundaries 0, .2, .4, .6, .8, 1.
    boundaries = t([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    q = rating_probabilities(t([0.1, 0.3, 0.5, 0.7, 0.9]), boundaries)
    assert torch.allclose(q.sum(dim=1), torch.ones(5, dtype=torch.float64))
    assert torch.equal(q.argmax(dim=1), torch.arange(5))
    grid = torch.linspace(0, 1, 101, dtype=torch.float64)
    assert grid[rating_probabilities(grid, boundaries)[:, 2].argmax()] == pytest.approx(0.5)


# ---------------------------------------------------------------------- the loss


def test_rating_loss_two_classes_hand_computed():
    # R̃ = 0, .5, .25, 1 with boundaries 0, .375, 1 (see the boundary test). Per segment
    # the logit gap (other class − own class) is −11.25, −3.75, −3.75, −18.75.
    loss = rating_loss(t([1.0, 3.0, 2.0, 5.0]), labels([0, 1, 0, 1]), n_classes=2, k=30.0)
    expected = (
        math.log1p(math.exp(-11.25)) + 2 * math.log1p(math.exp(-3.75)) + math.log1p(math.exp(-18.75))
    ) / 4
    assert loss.item() == pytest.approx(expected, rel=1e-9)


def test_rating_loss_three_classes_hand_computed():
    # R̃ = 0, .5, .25, .75, 1 with boundaries 0, .375, .625, 1. Logits −30(R̃−R̄_i)(R̃−R̄_{i+1}):
    #   R̃ = 0   (class 0):  0,      −7.03125, −18.75
    #   R̃ = .5  (class 1): −1.875,   .46875,  −1.875
    #   R̃ = .25 (class 0):  .9375,  −1.40625,  −8.4375
    #   R̃ = .75 (class 2): −8.4375, −1.40625,   .9375
    #   R̃ = 1   (class 2): −18.75,  −7.03125,   0
    loss = rating_loss(t([0.0, 4.0, 2.0, 6.0, 8.0]), labels([0, 1, 0, 2, 2]), n_classes=3, k=30.0)
    ends = math.log(1 + math.exp(-7.03125) + math.exp(-18.75))
    middle = math.log(1 + 2 * math.exp(-2.34375))
    inner = math.log(1 + math.exp(-2.34375) + math.exp(-9.375))
    assert loss.item() == pytest.approx((2 * ends + middle + 2 * inner) / 5, rel=1e-9)


def test_rating_loss_is_lower_when_the_ordering_matches_the_labels():
    ratings = labels([0, 0, 1, 1, 2, 2])
    matching = rating_loss(t([0.0, 1.0, 2.0, 3.0, 4.0, 5.0]), ratings, 3)
    reversed_ = rating_loss(t([5.0, 4.0, 3.0, 2.0, 1.0, 0.0]), ratings, 3)
    shuffled = rating_loss(t([2.0, 5.0, 0.0, 4.0, 1.0, 3.0]), ratings, 3)
    assert matching < shuffled
    assert matching < reversed_


def test_minimising_rating_loss_orders_returns_like_the_labels():
    ratings = labels([2, 0, 1, 0, 2, 1, 1, 0])
    returns = torch.tensor([0.3, 0.9, 0.1, 0.5, 0.2, 0.8, 0.4, 0.7], dtype=torch.float64, requires_grad=True)
    optimizer = torch.optim.Adam([returns], lr=0.05)
    first = rating_loss(returns, ratings, 3).item()
    for _ in range(100):
        optimizer.zero_grad()
        rating_loss(returns, ratings, 3).backward()
        optimizer.step()
    assert rating_loss(returns, ratings, 3).item() < first / 4
    low, mid, high = (returns[ratings == c].detach() for c in range(3))
    assert low.max() < mid.min() and mid.max() < high.min()


def finite_loss_and_grad(returns, ratings, n_classes):
    returns = returns.clone().requires_grad_()
    loss = rating_loss(returns, ratings, n_classes)
    (grad,) = torch.autograd.grad(loss, returns)
    return loss, grad


@pytest.mark.parametrize(
    ("returns", "ratings", "n_classes"),
    [
        ([1.0, 2.0, 3.0, 4.0], [1, 1, 2, 2], 3),  # empty first class
        ([1.0, 2.0, 3.0, 4.0], [0, 0, 2, 2], 3),  # empty middle class
        ([1.0, 2.0, 3.0, 4.0], [0, 0, 1, 1], 3),  # empty last class
        ([1.0, 2.0, 3.0, 4.0], [2, 2, 2, 2], 5),  # all labels in one class
        ([1.0, 1.0, 3.0, 3.0], [0, 1, 0, 1], 2),  # ties
        ([2.0, 2.0, 2.0, 2.0], [0, 1, 0, 1], 2),  # constant returns
        ([2.0, 2.0, 2.0], [0, 0, 0], 2),  # constant returns, one class
        ([7.0], [1], 2),  # a batch of one
        ([-1e6, 0.0, 1e6], [0, 1, 2], 3),  # a huge spread
    ],
)
def test_rating_loss_is_finite_in_degenerate_batches(returns, ratings, n_classes):
    for dtype in (torch.float32, torch.float64):
        loss, grad = finite_loss_and_grad(t(returns, dtype), labels(ratings), n_classes)
        assert torch.isfinite(loss)
        assert torch.all(torch.isfinite(grad))


def test_rating_loss_of_a_batch_of_one_has_zero_gradient():
    # R̃ = R − min R is identically 0 for one segment, so there is nothing to learn.
    loss, grad = finite_loss_and_grad(t([7.0]), labels([1]), 2)
    assert torch.equal(grad, t([0.0]))


def test_rating_loss_all_labels_in_one_class_prefers_the_inside_of_0_1():
    # Class 1 of 3 spans [0, 1]: its logit −k R̃ (R̃ − 1) is largest at R̃ = .5, so
    # segments in the middle cost less than the extremes (where all logits are ≤ 0).
    boundaries = rating_boundaries(t([0.0, 0.5, 1.0]), labels([1, 1, 1]), 3)
    assert torch.equal(boundaries, t([0.0, 0.0, 1.0, 1.0]))
    q = rating_probabilities(t([0.0, 0.5, 1.0]), boundaries)
    assert q[1, 1] > q[0, 1] and q[1, 1] > q[2, 1]


def test_rating_loss_gradcheck_when_boundaries_are_constant():
    # With every label in one class the boundaries are 0s and 1s whatever the returns,
    # so the numerical gradient of rating_loss itself matches the analytic one.
    returns = torch.tensor([0.3, -1.2, 2.5, 0.9, 1.7], dtype=torch.float64, requires_grad=True)
    for ratings, n_classes in ((labels([1] * 5), 3), (labels([0] * 5), 2), (labels([3] * 5), 4)):
        assert torch.autograd.gradcheck(lambda r: rating_loss(r, ratings, n_classes), (returns,))


def test_rating_loss_gradcheck_through_normalisation_with_detached_boundaries():
    # In general the boundaries move with the returns, but rating_loss treats them as
    # constants; the analytic gradient is that of the loss with boundaries held fixed.
    returns = torch.tensor([0.3, -1.2, 2.5, 0.9, 1.7, -0.4], dtype=torch.float64, requires_grad=True)
    ratings = labels([1, 0, 2, 0, 2, 1])
    boundaries = rating_boundaries(normalize_returns(returns), ratings, 3)

    def loss_with_fixed_boundaries(r):
        logits = rating_logits(normalize_returns(r), boundaries)
        return torch.nn.functional.cross_entropy(logits, ratings)

    assert torch.autograd.gradcheck(loss_with_fixed_boundaries, (returns,))
    (expected,) = torch.autograd.grad(loss_with_fixed_boundaries(returns), returns)
    (actual,) = torch.autograd.grad(rating_loss(returns, ratings, 3), returns)
    assert torch.allclose(actual, expected)


# ---------------------------------------------------------------- preferences


def test_preference_probabilities_are_bradley_terry():
    p = preference_probabilities(t([1.0, 0.0, 0.0]), t([0.0, 0.0, math.log(3.0)]))
    assert torch.allclose(p, t([math.e / (math.e + 1), 0.5, 0.25]))


def test_preference_loss_hand_computed():
    # Pair 0: a better, R̂_a − R̂_b = 1 -> −log σ(1).
    # Pair 1: b better, equal returns -> log 2.
    # Pair 2: equally good, gap 1 -> −(log σ(1) + log σ(−1)) / 2.
    loss = preference_loss(t([1.0, 0.0, 2.0]), t([0.0, 0.0, 1.0]), t([0.0, 1.0, 0.5]))
    nll_win = math.log1p(math.exp(-1.0))
    nll_lose = math.log1p(math.exp(1.0))
    expected = (nll_win + math.log(2.0) + (nll_win + nll_lose) / 2) / 3
    assert loss.item() == pytest.approx(expected, rel=1e-9)


def test_preference_loss_label_one_means_b_is_better():
    a_higher = t([2.0])
    b_lower = t([0.0])
    assert preference_loss(a_higher, b_lower, t([0.0])) < preference_loss(a_higher, b_lower, t([1.0]))


def test_preference_loss_is_finite_for_huge_gaps():
    returns_a = t([1e4, -1e4], torch.float32).requires_grad_()
    loss = preference_loss(returns_a, t([0.0, 0.0], torch.float32), t([1.0, 0.0], torch.float32))
    loss.backward()
    assert torch.isfinite(loss) and torch.all(torch.isfinite(returns_a.grad))
    assert loss.item() == pytest.approx(1e4)
