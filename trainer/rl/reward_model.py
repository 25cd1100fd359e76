"""Ensemble reward model r̂(s, a), trained on ratings (RbRL) or on preferences (PbRL).

Defaults are those of the authors' code (built on BPref): 3 members, each an MLP of
3 hidden layers × 256 with LeakyReLU and a tanh output, each with its own Adam (lr 3e-4),
minibatches of 128 labels.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from run_settings.sections import RewardModelConfig
from trainer.rl.losses import (
    normalize_returns,
    preference_loss,
    rating_boundaries,
    rating_logits,
    rating_loss,
)

# Segments per forward pass when evaluating; bounds memory for large candidate pools.
_EVAL_CHUNK = 1024


@dataclass(frozen=True)
class TrainReport:
    """Outcome of one retraining round, measured with the ensemble mean on all labels."""

    loss: float
    accuracy: float
    n_labels: int
    epochs: int


CLASS_BALANCE = ("none", "inverse_frequency", "balanced_sampling")


def class_weights(ratings: np.ndarray, n_classes: int) -> np.ndarray:
    """(B,) weight per label: 1 / (share of its class × classes present); mean weight 1."""
    counts = np.bincount(ratings, minlength=n_classes).astype(np.float64)
    present = np.count_nonzero(counts)
    return (len(ratings) / (present * counts[ratings])).astype(np.float32)


def mean_mlp_reward(layers: list[list[tuple[Tensor, Tensor]]], obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    """(N, obs_dim), (N, act_dim) -> (N,) float32: the members' mean r̂, from their layers' weights.

    Calls the layer functions directly rather than through the modules: for the few rows of a
    single env step the module-call overhead was about half the cost.
    """
    x = torch.from_numpy(np.concatenate([obs, act], axis=-1).astype(np.float32, copy=False))
    total = None
    for member in layers:
        h = x
        for j, (weight, bias) in enumerate(member):
            h = F.linear(h, weight, bias)
            h = F.leaky_relu(h) if j < len(member) - 1 else torch.tanh(h)
        total = h if total is None else total + h
    assert total is not None, "an ensemble has at least one member"
    return (total.squeeze(-1) / len(layers)).numpy()


def _build_member(in_dim: int, config: RewardModelConfig) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(config.n_hidden_layers):
        layers += [nn.Linear(width, config.hidden_size), nn.LeakyReLU()]
        width = config.hidden_size
    # tanh bounds each step's reward to [-1, 1], as in the authors' code.
    layers += [nn.Linear(width, 1), nn.Tanh()]
    return nn.Sequential(*layers)


class RewardEnsemble(nn.Module):
    """n_members MLPs r̂(s, a): 3×256 LeakyReLU, tanh output (authors' defaults), each with its own Adam."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: RewardModelConfig = RewardModelConfig(),
        seed: int = 0,
    ) -> None:
        super().__init__()
        if config.class_balance not in CLASS_BALANCE:
            raise ValueError(f"class_balance must be one of {CLASS_BALANCE}, got {config.class_balance!r}")
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.config = config
        self.seed = seed
        # A private RNG stream for the initial weights: same seed, same model, and the
        # caller's global torch RNG is left untouched.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.members = nn.ModuleList(
                _build_member(obs_dim + act_dim, config) for _ in range(config.n_members)
            )
        self.optimizers = [torch.optim.Adam(member.parameters(), lr=config.lr) for member in self.members]

    # ----------------------------------------------------------------- prediction

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        """Per-member rewards r̂(s, a).

        Args:
            obs: (..., obs_dim) observations.
            act: (..., act_dim) actions.
        Returns:
            (M, ...) rewards in [-1, 1], one leading row per member.
        """
        x = torch.cat([obs, act], dim=-1)
        return torch.stack([member(x).squeeze(-1) for member in self.members])

    def segment_returns(self, obs: Tensor, act: Tensor) -> Tensor:
        """Per-member discounted segment returns R̂(σ) = Σ_t γ^(t-1) r̂(s_t, a_t).

        Args:
            obs: (B, T, obs_dim) observations of B segments of T steps.
            act: (B, T, act_dim) actions.
        Returns:
            (M, B) returns.
        """
        return self._discounted(self(obs, act))

    @torch.no_grad()
    def predict_reward(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """Mean reward over members, for relabelling environment steps.

        Args:
            obs: (N, obs_dim) observations.
            act: (N, act_dim) actions.
        Returns:
            (N,) float32 rewards, equal to ``forward(obs, act).mean(0)``.
        """
        return mean_mlp_reward(self.layer_params(), obs, act)

    def layer_params(self) -> list[list[tuple[Tensor, Tensor]]]:
        """Per member, (weight, bias) of each Linear layer, in order."""
        return [
            [(layer.weight, layer.bias) for layer in member if isinstance(layer, nn.Linear)]
            for member in self.members
        ]

    @torch.no_grad()
    def member_segment_returns(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """Per-member segment returns, for query selection by disagreement.

        Args:
            obs: (B, T, obs_dim) observations.
            act: (B, T, act_dim) actions.
        Returns:
            (M, B) float32 returns.
        """
        obs_t, act_t = self._segments(obs, act)
        return self._eval_member_returns(obs_t, act_t).numpy()

    # ------------------------------------------------------------------- training

    def train_ratings(
        self,
        obs: np.ndarray,
        act: np.ndarray,
        ratings: np.ndarray,
        n_classes: int,
        rng: np.random.Generator,
        new: np.ndarray | None = None,
    ) -> TrainReport:
        """One retraining round on the rating labels with the RbRL loss.

        Each epoch trains on every label, or, with ``replay_size`` set and old labels given,
        on the new ones plus a random sample of the old (see RewardModelConfig.replay_size).
        Each member goes through the epoch's labels in its own random order, in minibatches
        of ``batch_size``; each minibatch's rating_loss fits boundaries to that minibatch.
        The round stops after ``epochs`` epochs or once the epoch's training accuracy
        (ensemble-mean returns as computed during the epoch, boundaries over the epoch's
        labels) reaches ``target_accuracy``.

        Args:
            obs: (B, T, obs_dim) observations of the rated segments.
            act: (B, T, act_dim) actions.
            ratings: (B,) integer classes in [0, n_classes).
            n_classes: number of rating classes n.
            rng: source of the shuffles.
            new: (B,) bool, True for labels not trained on before; None: all are new.
        Returns:
            loss and accuracy of the ensemble mean on all labels after the round.
        """
        obs_t, act_t = self._segments(obs, act)
        ratings_t = _ratings_tensor(ratings, obs_t.shape[0], n_classes)
        balance = self.config.class_balance
        weights = class_weights(ratings_t.numpy(), n_classes)
        weights_t = torch.from_numpy(weights) if balance == "inverse_frequency" else None
        sampling = weights / weights.sum() if balance == "balanced_sampling" else None

        def step(member: nn.Module, idx: Tensor) -> tuple[Tensor, Tensor]:
            returns = self._discounted(self._member_rewards(member, obs_t[idx], act_t[idx]))
            batch_weights = weights_t[idx] if weights_t is not None else None
            return rating_loss(returns, ratings_t[idx], n_classes, self.config.k, batch_weights), returns

        def epoch_accuracy(mean_returns: Tensor, idx: Tensor) -> float:
            return _rating_accuracy(mean_returns, ratings_t[idx], n_classes, self.config.k)

        epochs = self._run_round(obs_t.shape[0], step, epoch_accuracy, rng, new=new, sampling=sampling)
        mean_returns = self._eval_member_returns(obs_t, act_t).mean(dim=0)
        return TrainReport(
            loss=float(rating_loss(mean_returns, ratings_t, n_classes, self.config.k)),
            accuracy=_rating_accuracy(mean_returns, ratings_t, n_classes, self.config.k),
            n_labels=int(obs_t.shape[0]),
            epochs=epochs,
        )

    def train_preferences(
        self,
        obs_a: np.ndarray,
        act_a: np.ndarray,
        obs_b: np.ndarray,
        act_b: np.ndarray,
        preferences: np.ndarray,
        rng: np.random.Generator,
        new: np.ndarray | None = None,
    ) -> TrainReport:
        """One retraining round on the preference labels with the Bradley–Terry loss.

        Epochs, replay and early stopping as in ``train_ratings``.

        Args:
            obs_a, act_a: (B, T, ·) segments a of the B pairs.
            obs_b, act_b: (B, T, ·) segments b.
            preferences: (B,) 0 = a better, 1 = b better, 0.5 = equally good.
            rng: source of the shuffles.
            new: (B,) bool, True for pairs not trained on before; None: all are new.
        Returns:
            loss and accuracy (ties ignored) of the ensemble mean on all labels.
        """
        obs_a_t, act_a_t = self._segments(obs_a, act_a)
        obs_b_t, act_b_t = self._segments(obs_b, act_b)
        if obs_a_t.shape != obs_b_t.shape:
            raise ValueError(
                f"segments a and b differ in shape: {tuple(obs_a_t.shape)} vs {tuple(obs_b_t.shape)}"
            )
        prefs_t = _preferences_tensor(preferences, obs_a_t.shape[0])
        n_pairs = obs_a_t.shape[0]
        # Both segments of a pair are stacked into one forward pass.
        obs_t = torch.cat([obs_a_t, obs_b_t])
        act_t = torch.cat([act_a_t, act_b_t])

        def step(member: nn.Module, idx: Tensor) -> tuple[Tensor, Tensor]:
            both = torch.cat([idx, idx + n_pairs])
            returns = self._discounted(self._member_rewards(member, obs_t[both], act_t[both]))
            returns_a, returns_b = returns[: len(idx)], returns[len(idx) :]
            # The "returns" handed back for the epoch accuracy are the margins R̂_a − R̂_b.
            return preference_loss(returns_a, returns_b, prefs_t[idx]), returns_a - returns_b

        def epoch_accuracy(mean_margins: Tensor, idx: Tensor) -> float:
            return _preference_accuracy(mean_margins, prefs_t[idx])

        epochs = self._run_round(n_pairs, step, epoch_accuracy, rng, new=new)
        mean_returns = self._eval_member_returns(obs_t, act_t).mean(dim=0)
        returns_a, returns_b = mean_returns[:n_pairs], mean_returns[n_pairs:]
        return TrainReport(
            loss=float(preference_loss(returns_a, returns_b, prefs_t)),
            accuracy=_preference_accuracy(returns_a - returns_b, prefs_t),
            n_labels=int(n_pairs),
            epochs=epochs,
        )

    @torch.no_grad()
    def rating_accuracy(self, obs: np.ndarray, act: np.ndarray, ratings: np.ndarray, n_classes: int) -> float:
        """Share of segments whose most likely class, argmax_i Q_σ(i), is their rating.

        R̃ and the boundaries are computed over all given labels from the ensemble-mean
        returns.

        Args:
            obs: (B, T, obs_dim), act: (B, T, act_dim), ratings: (B,) classes.
        """
        obs_t, act_t = self._segments(obs, act)
        ratings_t = _ratings_tensor(ratings, obs_t.shape[0], n_classes)
        mean_returns = self._eval_member_returns(obs_t, act_t).mean(dim=0)
        return _rating_accuracy(mean_returns, ratings_t, n_classes, self.config.k)

    @torch.no_grad()
    def preference_accuracy(
        self,
        obs_a: np.ndarray,
        act_a: np.ndarray,
        obs_b: np.ndarray,
        act_b: np.ndarray,
        preferences: np.ndarray,
    ) -> float:
        """Share of decided pairs (label 0 or 1) whose preferred segment has the higher
        ensemble-mean return; NaN when every label is 0.5.

        Args:
            obs_a, act_a, obs_b, act_b: (B, T, ·) the pairs' segments; preferences: (B,).
        """
        obs_a_t, act_a_t = self._segments(obs_a, act_a)
        obs_b_t, act_b_t = self._segments(obs_b, act_b)
        prefs_t = _preferences_tensor(preferences, obs_a_t.shape[0])
        returns_a = self._eval_member_returns(obs_a_t, act_a_t).mean(dim=0)
        returns_b = self._eval_member_returns(obs_b_t, act_b_t).mean(dim=0)
        return _preference_accuracy(returns_a - returns_b, prefs_t)

    # ---------------------------------------------------------------- checkpoints

    def checkpoint_state(self) -> dict[str, Any]:
        """Everything needed to resume: dims, config, seed, members' weights and each
        member's Adam state. Deep-copied, so later training does not alter it; plain
        tensors and Python values, suitable for ``torch.save``."""
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "config": dataclasses.asdict(self.config),
            "seed": self.seed,
            "members": [copy.deepcopy(member.state_dict()) for member in self.members],
            "optimizers": [copy.deepcopy(opt.state_dict()) for opt in self.optimizers],
        }

    @classmethod
    def from_checkpoint_state(cls, state: dict[str, Any]) -> RewardEnsemble:
        """Rebuild an ensemble saved by ``checkpoint_state``."""
        model = cls(
            obs_dim=state["obs_dim"],
            act_dim=state["act_dim"],
            config=RewardModelConfig(**state["config"]),
            seed=state["seed"],
        )
        for member, member_state in zip(model.members, state["members"], strict=True):
            member.load_state_dict(member_state)
        for opt, opt_state in zip(model.optimizers, state["optimizers"], strict=True):
            opt.load_state_dict(copy.deepcopy(opt_state))
        return model

    # ------------------------------------------------------------------- helpers

    def _run_round(
        self,
        n_labels: int,
        step: Callable[[nn.Module, Tensor], tuple[Tensor, Tensor]],
        epoch_accuracy: Callable[[Tensor, Tensor], float],
        rng: np.random.Generator,
        new: np.ndarray | None = None,
        sampling: np.ndarray | None = None,
    ) -> int:
        """Train every member for up to ``epochs`` epochs; returns the epochs run.

        ``sampling``, if given, is a (n_labels,) probability per label: each member's epoch
        then draws as many labels as the epoch has, with replacement, instead of a permutation.

        ``step(member, idx)`` gives the minibatch loss and the per-label values (returns
        or margins) the member predicted for ``idx`` before its update; these, averaged
        over members, give the epoch's training accuracy at no extra forward pass.
        """
        new_idx, old_idx = self._split_new(n_labels, new)
        epochs_run = 0
        for _ in range(self.config.epochs):
            epochs_run += 1
            epoch_idx = self._epoch_labels(new_idx, old_idx, rng)
            n_batches = math.ceil(len(epoch_idx) / self.config.batch_size)
            epoch_values = torch.zeros(len(self.members), n_labels)
            for m, (member, opt) in enumerate(zip(self.members, self.optimizers)):
                if sampling is None:
                    order = rng.permutation(epoch_idx)
                else:
                    p = sampling[epoch_idx]
                    order = rng.choice(epoch_idx, len(epoch_idx), p=p / p.sum())
                # Near-equal minibatches (array_split) avoid a tiny last batch, whose
                # rating boundaries would be fitted to one or two labels.
                for idx in np.array_split(order, n_batches):
                    idx_t = torch.from_numpy(idx)
                    loss, values = step(member, idx_t)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    epoch_values[m, idx_t] = values.detach()
            epoch_t = torch.from_numpy(epoch_idx)
            if epoch_accuracy(epoch_values.mean(dim=0)[epoch_t], epoch_t) >= self.config.target_accuracy:
                break
        return epochs_run

    @staticmethod
    def _split_new(n_labels: int, new: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the new labels and of the old ones."""
        if new is None:
            return np.arange(n_labels), np.arange(0)
        new_arr = np.asarray(new)
        if new_arr.shape != (n_labels,) or new_arr.dtype != np.bool_:
            raise ValueError(f"new must be a ({n_labels},) bool array, got {new_arr.dtype} {new_arr.shape}")
        return np.flatnonzero(new_arr), np.flatnonzero(~new_arr)

    def _epoch_labels(self, new_idx: np.ndarray, old_idx: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """This epoch's labels: all of them, or the new ones plus a sample of the old (replay)."""
        cap = self.config.replay_size
        if cap is None or len(new_idx) + len(old_idx) <= cap:
            return np.concatenate([new_idx, old_idx])
        n_old = max(0, cap - len(new_idx))
        return np.concatenate([new_idx, rng.choice(old_idx, n_old, replace=False)])

    def _segments(self, obs: np.ndarray, act: np.ndarray) -> tuple[Tensor, Tensor]:
        """Checked float32 tensors (B, T, obs_dim) and (B, T, act_dim)."""
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        act_t = torch.as_tensor(np.asarray(act, dtype=np.float32))
        if obs_t.ndim != 3 or act_t.ndim != 3 or obs_t.shape[:2] != act_t.shape[:2]:
            raise ValueError(
                f"need (B, T, ·) segments, got obs {tuple(obs_t.shape)} and act {tuple(act_t.shape)}"
            )
        if obs_t.shape[2] != self.obs_dim or act_t.shape[2] != self.act_dim:
            raise ValueError(
                f"expected obs_dim {self.obs_dim} and act_dim {self.act_dim}, "
                f"got {obs_t.shape[2]} and {act_t.shape[2]}"
            )
        if obs_t.shape[0] == 0:
            raise ValueError("need at least one segment")
        return obs_t, act_t

    @staticmethod
    def _member_rewards(member: nn.Module, obs: Tensor, act: Tensor) -> Tensor:
        """(B, T, ·) -> (B, T) rewards of one member."""
        return member(torch.cat([obs, act], dim=-1)).squeeze(-1)

    def _discounted(self, rewards: Tensor) -> Tensor:
        """(..., T) rewards -> (...) returns Σ_t γ^(t-1) r_t."""
        if self.config.gamma == 1.0:
            return rewards.sum(dim=-1)
        steps = torch.arange(rewards.shape[-1], dtype=rewards.dtype)
        return (rewards * self.config.gamma**steps).sum(dim=-1)

    @torch.no_grad()
    def _eval_member_returns(self, obs: Tensor, act: Tensor) -> Tensor:
        """(B, T, ·) -> (M, B) returns without gradient, in chunks of segments."""
        chunks = [
            self.segment_returns(obs[i : i + _EVAL_CHUNK], act[i : i + _EVAL_CHUNK])
            for i in range(0, obs.shape[0], _EVAL_CHUNK)
        ]
        return torch.cat(chunks, dim=1)


def _rating_accuracy(returns: Tensor, ratings: Tensor, n_classes: int, k: float) -> float:
    """(B,) returns, (B,) classes -> share with argmax Q == rating, boundaries over all."""
    normalized = normalize_returns(returns)
    boundaries = rating_boundaries(normalized, ratings, n_classes)
    predicted = rating_logits(normalized, boundaries, k).argmax(dim=-1)
    return float((predicted == ratings).float().mean())


def _preference_accuracy(margins: Tensor, preferences: Tensor) -> float:
    """(B,) margins R̂_a − R̂_b, (B,) labels -> share of decided pairs ranked right."""
    decided = preferences != 0.5
    if not bool(decided.any()):
        return float("nan")
    # Labels below 0.5 favour a, so a correct model has a positive margin there.
    correct = torch.where(preferences[decided] < 0.5, margins[decided] > 0, margins[decided] < 0)
    return float(correct.float().mean())


def _ratings_tensor(ratings: np.ndarray, n_labels: int, n_classes: int) -> Tensor:
    ratings_arr = np.asarray(ratings)
    if ratings_arr.shape != (n_labels,):
        raise ValueError(f"ratings must be ({n_labels},), got {ratings_arr.shape}")
    if not np.all(ratings_arr == np.round(ratings_arr)):
        raise ValueError("ratings must be integer classes")
    if n_classes < 2 or ratings_arr.min() < 0 or ratings_arr.max() >= n_classes:
        raise ValueError(f"ratings must lie in [0, {n_classes}) with n_classes >= 2")
    return torch.as_tensor(ratings_arr.astype(np.int64))


def _preferences_tensor(preferences: np.ndarray, n_pairs: int) -> Tensor:
    prefs_t = torch.as_tensor(np.asarray(preferences, dtype=np.float32))
    if prefs_t.shape != (n_pairs,):
        raise ValueError(f"preferences must be ({n_pairs},), got {tuple(prefs_t.shape)}")
    if bool(((prefs_t < 0) | (prefs_t > 1)).any()):
        raise ValueError("preferences must lie in [0, 1] (0 = a better, 1 = b better, 0.5 = equal)")
    return prefs_t
