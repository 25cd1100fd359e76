"""The reward ensemble learns a known reward from ratings and from preferences."""

import dataclasses
import io

import numpy as np
import pytest
import torch

from run_settings.sections import RewardModelConfig
from trainer.rl.reward_model import RewardEnsemble, TrainReport

OBS_DIM, ACT_DIM, T = 4, 2, 5
TRUE_WEIGHTS = np.array([1.0, -0.5, 0.25, 0.0])

# Small and quick; the method is the same as at the default sizes.
SMALL = RewardModelConfig(n_members=3, hidden_size=32, n_hidden_layers=2, lr=3e-3, batch_size=64, epochs=20)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """For models this small, intra-op threads cost more than they give, and on a busy
    2-core machine they make these tests ten times slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def segments(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n random segments and their true returns Σ_t w·s_t (the action does not matter)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, T, OBS_DIM)).astype(np.float32)
    act = rng.normal(size=(n, T, ACT_DIM)).astype(np.float32)
    return obs, act, (obs @ TRUE_WEIGHTS).sum(axis=1)


def rate(true_returns: np.ndarray, n_classes: int, lo: float = -5.0, hi: float = 5.0) -> np.ndarray:
    """Rating oracle: n evenly spaced bins over [lo, hi]; outside goes to the end classes."""
    edges = np.linspace(lo, hi, n_classes + 1)[1:-1]
    return np.digitize(true_returns, edges)


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    rank_x = np.argsort(np.argsort(x))
    rank_y = np.argsort(np.argsort(y))
    return float(np.corrcoef(rank_x, rank_y)[0, 1])


@pytest.mark.parametrize("n_classes", [2, 4])
def test_training_on_ratings_learns_the_true_reward(n_classes):
    obs, act, true = segments(200, seed=1)
    ratings = rate(true, n_classes)
    model = RewardEnsemble(OBS_DIM, ACT_DIM, SMALL, seed=0)
    before = model.rating_accuracy(obs, act, ratings, n_classes)

    report = model.train_ratings(obs, act, ratings, n_classes, np.random.default_rng(0))

    assert isinstance(report, TrainReport)
    assert report.n_labels == 200 and 1 <= report.epochs <= SMALL.epochs
    assert report.accuracy == pytest.approx(model.rating_accuracy(obs, act, ratings, n_classes))
    assert report.accuracy > 0.85 and report.accuracy > before + 0.2
    # Held-out segments: predicted returns rank like the true ones.
    test_obs, test_act, test_true = segments(300, seed=2)
    predicted = model.member_segment_returns(test_obs, test_act).mean(axis=0)
    assert spearman(predicted, test_true) > 0.9
    assert np.corrcoef(predicted, test_true)[0, 1] > 0.85
    assert model.rating_accuracy(test_obs, test_act, rate(test_true, n_classes), n_classes) > 0.75


def test_training_on_preferences_learns_the_true_reward():
    obs_a, act_a, true_a = segments(200, seed=3)
    obs_b, act_b, true_b = segments(200, seed=4)
    preferences = np.where(true_a > true_b, 0.0, 1.0)
    preferences[np.abs(true_a - true_b) < 0.1] = 0.5
    model = RewardEnsemble(OBS_DIM, ACT_DIM, SMALL, seed=0)

    report = model.train_preferences(obs_a, act_a, obs_b, act_b, preferences, np.random.default_rng(0))

    assert report.n_labels == 200
    assert report.accuracy == pytest.approx(model.preference_accuracy(obs_a, act_a, obs_b, act_b, preferences))
    assert report.accuracy > 0.9
    test_obs, test_act, test_true = segments(300, seed=5)
    predicted = model.member_segment_returns(test_obs, test_act).mean(axis=0)
    assert spearman(predicted, test_true) > 0.85
    assert np.corrcoef(predicted, test_true)[0, 1] > 0.85


def test_preference_accuracy_counts_decided_pairs_only():
    model = RewardEnsemble(OBS_DIM, ACT_DIM, SMALL, seed=0)
    obs, act, _ = segments(3, seed=6)
    returns = model.member_segment_returns(obs, act).mean(axis=0)
    hi, lo = int(np.argmax(returns)), int(np.argmin(returns))
    pairs = (obs[[hi, hi, lo]], act[[hi, hi, lo]], obs[[lo, lo, hi]], act[[lo, lo, hi]])
    # Pair 0 right (a better), pair 1 wrong (b better), pair 2 a tie and ignored.
    assert model.preference_accuracy(*pairs, np.array([0.0, 1.0, 0.5])) == pytest.approx(0.5)
    assert np.isnan(model.preference_accuracy(*pairs, np.array([0.5, 0.5, 0.5])))


def test_a_single_label_trains_without_nan():
    obs, act, _ = segments(1, seed=7)
    model = RewardEnsemble(OBS_DIM, ACT_DIM, SMALL, seed=0)
    report = model.train_ratings(obs, act, np.array([1]), 3, np.random.default_rng(0))
    assert np.isfinite(report.loss)
    assert np.all(np.isfinite(model.predict_reward(obs[0], act[0])))

    obs_b, act_b, _ = segments(1, seed=8)
    report = model.train_preferences(obs, act, obs_b, act_b, np.array([0.0]), np.random.default_rng(0))
    assert np.isfinite(report.loss)
    assert np.all(np.isfinite(model.member_segment_returns(obs, act)))


def test_all_labels_in_one_class_trains_without_nan():
    obs, act, _ = segments(50, seed=9)
    model = RewardEnsemble(OBS_DIM, ACT_DIM, SMALL, seed=0)
    report = model.train_ratings(obs, act, np.full(50, 2), 5, np.random.default_rng(0))
    assert np.isfinite(report.loss)
    assert np.all(np.isfinite(model.member_segment_returns(obs, act)))


def test_a_round_stops_early_once_accuracy_reaches_the_target():
    obs, act, true = segments(100, seed=10)
    ratings = rate(true, 2)
    quick = RewardEnsemble(OBS_DIM, ACT_DIM, dataclasses.replace(SMALL, target_accuracy=0.0), seed=0)
    assert quick.train_ratings(obs, act, ratings, 2, np.random.default_rng(0)).epochs == 1
    never = RewardEnsemble(OBS_DIM, ACT_DIM, dataclasses.replace(SMALL, epochs=3, target_accuracy=1.1), seed=0)
    assert never.train_ratings(obs, act, ratings, 2, np.random.default_rng(0)).epochs == 3


def test_train_ratings_rejects_bad_labels():
    obs, act, _ = segments(4, seed=11)
    model = RewardEnsemble(OBS_DIM, ACT_DIM, SMALL)
    with pytest.raises(ValueError):
        model.train_ratings(obs, act, np.array([0, 1, 2, 3]), 3, np.random.default_rng(0))
    with pytest.raises(ValueError):
        model.train_ratings(obs, act, np.array([0, 1]), 3, np.random.default_rng(0))
    with pytest.raises(ValueError):
        model.train_ratings(obs[:, :, :2], act, np.array([0, 1, 0, 1]), 2, np.random.default_rng(0))


# ------------------------------------------------------------------- prediction


def test_predict_reward_shape_dtype_and_value():
    model = RewardEnsemble(OBS_DIM, ACT_DIM, SMALL, seed=0)
    obs = np.random.default_rng(0).normal(size=(7, OBS_DIM))  # float64 on purpose
    act = np.random.default_rng(1).normal(size=(7, ACT_DIM))
    rewards = model.predict_reward(obs, act)
    assert rewards.shape == (7,) and rewards.dtype == np.float32
    assert np.all(np.abs(rewards) <= 1.0)  # tanh output
    with torch.no_grad():
        expected = model(torch.tensor(obs, dtype=torch.float32), torch.tensor(act, dtype=torch.float32)).mean(0)
    np.testing.assert_allclose(rewards, expected.numpy(), rtol=1e-5, atol=1e-6)


def test_predict_reward_follows_training():
    obs, act, true = segments(64, seed=12)
    model = RewardEnsemble(OBS_DIM, ACT_DIM, dataclasses.replace(SMALL, epochs=2), seed=0)
    before = model.predict_reward(obs[:, 0], act[:, 0])
    model.train_ratings(obs, act, rate(true, 2), 2, np.random.default_rng(0))
    after = model.predict_reward(obs[:, 0], act[:, 0])
    assert not np.allclose(before, after)
    with torch.no_grad():
        expected = model(torch.from_numpy(obs[:, 0]), torch.from_numpy(act[:, 0])).mean(0).numpy()
    np.testing.assert_allclose(after, expected, rtol=1e-5, atol=1e-6)


def test_segment_returns_are_discounted_sums_per_member():
    config = dataclasses.replace(SMALL, gamma=0.5)
    model = RewardEnsemble(OBS_DIM, ACT_DIM, config, seed=0)
    obs, act, _ = segments(3, seed=13)
    obs_t, act_t = torch.from_numpy(obs), torch.from_numpy(act)
    with torch.no_grad():
        rewards = model(obs_t, act_t)  # (M, B, T)
        returns = model.segment_returns(obs_t, act_t)
    assert rewards.shape == (3, 3, T) and returns.shape == (3, 3)
    expected = sum(0.5**t * rewards[:, :, t] for t in range(T))
    assert torch.allclose(returns, expected, atol=1e-6)
    np.testing.assert_allclose(model.member_segment_returns(obs, act), expected.numpy(), atol=1e-6)


def test_same_seed_same_model_and_global_rng_untouched():
    obs, act, _ = segments(2, seed=14)
    torch.manual_seed(123)
    expected_draw = torch.rand(1)
    torch.manual_seed(123)
    a = RewardEnsemble(OBS_DIM, ACT_DIM, SMALL, seed=5)
    assert torch.equal(torch.rand(1), expected_draw)
    b = RewardEnsemble(OBS_DIM, ACT_DIM, SMALL, seed=5)
    c = RewardEnsemble(OBS_DIM, ACT_DIM, SMALL, seed=6)
    np.testing.assert_array_equal(a.member_segment_returns(obs, act), b.member_segment_returns(obs, act))
    assert not np.allclose(a.member_segment_returns(obs, act), c.member_segment_returns(obs, act))
    # Members start different from each other, or disagreement would be 0.
    returns = a.member_segment_returns(obs, act)
    assert not np.allclose(returns[0], returns[1])


def test_default_architecture_is_the_authors():
    model = RewardEnsemble(17, 6)
    assert len(model.members) == 3 and len(model.optimizers) == 3
    linears = [m for m in model.members[0] if isinstance(m, torch.nn.Linear)]
    shapes = [(layer.in_features, layer.out_features) for layer in linears]
    assert shapes == [(23, 256), (256, 256), (256, 256), (256, 1)]
    assert isinstance(model.members[0][1], torch.nn.LeakyReLU)
    assert isinstance(model.members[0][-1], torch.nn.Tanh)
    assert all(isinstance(opt, torch.optim.Adam) and opt.defaults["lr"] == 3e-4 for opt in model.optimizers)


# ------------------------------------------------------------------ checkpoints


def test_checkpoint_round_trip_keeps_predictions_and_optimizer_state():
    obs, act, true = segments(80, seed=15)
    ratings = rate(true, 3)
    config = dataclasses.replace(SMALL, epochs=2, target_accuracy=1.1)
    model = RewardEnsemble(OBS_DIM, ACT_DIM, config, seed=0)
    model.train_ratings(obs, act, ratings, 3, np.random.default_rng(0))

    buffer = io.BytesIO()
    torch.save(model.checkpoint_state(), buffer)
    buffer.seek(0)
    restored = RewardEnsemble.from_checkpoint_state(torch.load(buffer))  # weights_only load

    assert restored.config == config
    np.testing.assert_array_equal(restored.member_segment_returns(obs, act), model.member_segment_returns(obs, act))
    step_obs, step_act = obs[:, 0], act[:, 0]
    np.testing.assert_array_equal(restored.predict_reward(step_obs, step_act), model.predict_reward(step_obs, step_act))
    for original, loaded in zip(model.optimizers, restored.optimizers):
        original_state, loaded_state = original.state_dict(), loaded.state_dict()
        assert original_state["param_groups"] == loaded_state["param_groups"]
        assert original_state["state"].keys() == loaded_state["state"].keys()
        for key, values in original_state["state"].items():
            for name, value in values.items():
                assert torch.equal(value, loaded_state["state"][key][name])

    # Training both on from here gives the same model: Adam's moments came back too.
    model.train_ratings(obs, act, ratings, 3, np.random.default_rng(1))
    restored.train_ratings(obs, act, ratings, 3, np.random.default_rng(1))
    np.testing.assert_array_equal(restored.member_segment_returns(obs, act), model.member_segment_returns(obs, act))


def test_checkpoint_state_is_a_snapshot():
    obs, act, true = segments(40, seed=16)
    model = RewardEnsemble(OBS_DIM, ACT_DIM, dataclasses.replace(SMALL, epochs=1), seed=0)
    state = model.checkpoint_state()
    snapshot = RewardEnsemble.from_checkpoint_state(state).member_segment_returns(obs, act)
    model.train_ratings(obs, act, rate(true, 2), 2, np.random.default_rng(0))
    restored = RewardEnsemble.from_checkpoint_state(state)
    np.testing.assert_array_equal(restored.member_segment_returns(obs, act), snapshot)


def test_class_weights_are_inverse_frequencies_with_mean_one() -> None:
    from trainer.rl.reward_model import class_weights

    w = class_weights(np.array([0, 0, 0, 1]), n_classes=3)  # class 2 empty
    # 4 labels, 2 classes present: class 0 -> 4/(2*3), class 1 -> 4/(2*1)
    np.testing.assert_allclose(w, [2 / 3, 2 / 3, 2 / 3, 2.0])
    assert w.mean() == pytest.approx(1.0)


def test_weighted_rating_loss_is_the_weighted_mean_of_per_label_losses() -> None:
    import torch

    from trainer.rl.losses import rating_loss

    returns = torch.tensor([0.0, 1.0, 2.0, 3.0], dtype=torch.float64)
    ratings = torch.tensor([0, 0, 1, 1])
    each = [float(rating_loss(returns, ratings, 2, weights=torch.eye(4, dtype=torch.float64)[i])) for i in range(4)]
    weights = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    expected = sum(w * e for w, e in zip(weights.tolist(), each)) / 10.0
    assert float(rating_loss(returns, ratings, 2, weights=weights)) == pytest.approx(expected)
    assert float(rating_loss(returns, ratings, 2, weights=torch.ones(4, dtype=torch.float64))) == pytest.approx(
        float(rating_loss(returns, ratings, 2))
    )


@pytest.mark.parametrize("balance", ["inverse_frequency", "balanced_sampling"])
def test_class_balance_options_train_on_skewed_ratings(balance: str) -> None:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(60, 5, 3)).astype(np.float32)
    act = rng.normal(size=(60, 5, 2)).astype(np.float32)
    true = obs[..., 0].sum(axis=1)
    ratings = (true > np.quantile(true, 0.9)).astype(np.int64)  # 90% in class 0
    model = RewardEnsemble(3, 2, RewardModelConfig(epochs=30, hidden_size=32, class_balance=balance), seed=0)
    report = model.train_ratings(obs, act, ratings, 2, rng)
    assert np.isfinite(report.loss) and report.accuracy > 0.8


def test_unknown_class_balance_is_refused() -> None:
    with pytest.raises(ValueError, match="class_balance"):
        RewardEnsemble(3, 2, RewardModelConfig(class_balance="oversample"))


def _spy_epochs(monkeypatch: pytest.MonkeyPatch) -> list[np.ndarray]:
    """Records each epoch's label indices (the real method still runs)."""
    epochs: list[np.ndarray] = []
    real = RewardEnsemble._epoch_labels

    def spy(self, new_idx, old_idx, rng):  # type: ignore[no-untyped-def]
        chosen = real(self, new_idx, old_idx, rng)
        epochs.append(chosen)
        return chosen

    monkeypatch.setattr(RewardEnsemble, "_epoch_labels", spy)
    return epochs


@pytest.mark.parametrize("kind", ["rating", "preference"])
def test_replay_trains_each_epoch_on_every_new_label_and_a_sample_of_old_ones(kind, monkeypatch) -> None:
    config = dataclasses.replace(SMALL, epochs=3, target_accuracy=1.1, replay_size=40, batch_size=16)
    model = RewardEnsemble(OBS_DIM, ACT_DIM, config, seed=0)
    obs, act, true = segments(200, seed=8)
    new = np.zeros(200, dtype=bool)
    new[[3, 50, 199]] = True
    epochs = _spy_epochs(monkeypatch)
    steps = [0]
    for opt in model.optimizers:
        real_step = opt.step

        def counted(*args, _real=real_step, **kwargs):  # type: ignore[no-untyped-def]
            steps[0] += 1
            return _real(*args, **kwargs)

        opt.step = counted  # type: ignore[method-assign]
    rng = np.random.default_rng(0)
    if kind == "rating":
        report = model.train_ratings(obs, act, rate(true, 3), 3, rng, new=new)
    else:
        half = 100
        prefs = (true[:half] < true[half:]).astype(np.float32)
        new = new[:half] | new[half:]
        report = model.train_preferences(obs[:half], act[:half], obs[half:], act[half:], prefs, rng, new=new)

    assert report.epochs == 3 and len(epochs) == 3
    new_idx = set(np.flatnonzero(new).tolist())
    for chosen in epochs:
        assert len(chosen) == 40 and len(set(chosen.tolist())) == 40
        assert new_idx <= set(chosen.tolist())
    assert any(not np.array_equal(np.sort(a), np.sort(b)) for a, b in zip(epochs, epochs[1:]))  # fresh samples
    # 40 labels in minibatches of 16: 3 minibatches per member per epoch.
    assert steps[0] == 3 * 3 * len(model.members)
    # The report still covers every label.
    assert report.n_labels == len(new)


def test_without_new_or_replay_every_epoch_covers_all_labels(monkeypatch) -> None:
    obs, act, true = segments(120, seed=9)
    for config, new in [
        (dataclasses.replace(SMALL, epochs=2, target_accuracy=1.1, replay_size=40), None),
        (dataclasses.replace(SMALL, epochs=2, target_accuracy=1.1, replay_size=None), np.arange(120) < 5),
        (dataclasses.replace(SMALL, epochs=2, target_accuracy=1.1, replay_size=500), np.arange(120) < 5),
    ]:
        epochs = _spy_epochs(monkeypatch)
        RewardEnsemble(OBS_DIM, ACT_DIM, config, seed=0).train_ratings(
            obs, act, rate(true, 2), 2, np.random.default_rng(0), new=new
        )
        assert [sorted(e.tolist()) for e in epochs] == [list(range(120))] * 2


def test_replay_round_keeps_the_model_right_on_old_labels() -> None:
    """The point of replay: a short round on new labels does not forget the old ones."""
    model = RewardEnsemble(OBS_DIM, ACT_DIM, dataclasses.replace(SMALL, replay_size=64), seed=0)
    obs, act, true = segments(400, seed=10)
    ratings = rate(true, 3)
    rng = np.random.default_rng(0)
    first = model.train_ratings(obs[:390], act[:390], ratings[:390], 3, rng)
    new = np.arange(400) >= 390
    report = model.train_ratings(obs, act, ratings, 3, rng, new=new)
    assert first.accuracy > 0.8
    assert report.accuracy > first.accuracy - 0.05


def test_new_must_be_a_bool_mask_of_the_labels() -> None:
    model = RewardEnsemble(OBS_DIM, ACT_DIM, SMALL, seed=0)
    obs, act, true = segments(10, seed=11)
    with pytest.raises(ValueError, match="new must be"):
        model.train_ratings(obs, act, rate(true, 2), 2, np.random.default_rng(0), new=np.ones(9, dtype=bool))
    with pytest.raises(ValueError, match="new must be"):
        model.train_ratings(obs, act, rate(true, 2), 2, np.random.default_rng(0), new=np.ones(10))
