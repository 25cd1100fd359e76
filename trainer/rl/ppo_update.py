"""PPO's update with its minibatch loss as one compiled graph.

On CPU the MLP policy's minibatch step is a few small matrix products among some two hundred
small tensor ops, each costing microseconds of dispatch: on this project's 2-core machine the
ops cost more than the arithmetic. `torch.compile` turns the loss and its backward pass into a
few fused kernels; the rest of the update (minibatch order, optimiser, gradient clipping,
learning-rate and clip-range schedules) is SB3's PPO as it is. Measured in docs/benchmarks.md,
"Trainer throughput".
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBufferSamples
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.utils import explained_variance

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LossCoefficients:
    """The terms of PPO's objective that stay fixed within one update."""

    clip_range: float
    clip_range_vf: float | None
    ent_coef: float
    vf_coef: float
    normalize_advantage: bool


def ppo_loss(
    policy: ActorCriticPolicy,
    observations: torch.Tensor,
    actions: torch.Tensor,
    old_values: torch.Tensor,
    old_log_prob: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    clip_range: float,
    clip_range_vf: float | None,
    ent_coef: float,
    vf_coef: float,
    normalize_advantage: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO's clipped objective on one minibatch (Schulman et al. 2017, eq. 9, with SB3's
    entropy and value terms), and beside it, detached, what SB3 logs of it: policy, value and
    entropy losses, clip fraction and approximate KL (Schulman's k3 estimator).

    The ops are SB3's PPO.train's in its order, so that run eagerly the update is SB3's to the
    bit (tests/trainer/rl/test_ppo_update.py).
    """
    values, log_prob, entropy = policy.evaluate_actions(observations, actions)
    values = values.flatten()
    if normalize_advantage and len(advantages) > 1:  # one sample has no spread to divide by
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    ratio = torch.exp(log_prob - old_log_prob)
    policy_loss_1 = advantages * ratio
    policy_loss_2 = advantages * torch.clamp(ratio, 1 - clip_range, 1 + clip_range)
    policy_loss = -torch.min(policy_loss_1, policy_loss_2).mean()
    if clip_range_vf is None:
        values_pred = values
    else:
        values_pred = old_values + torch.clamp(values - old_values, -clip_range_vf, clip_range_vf)
    value_loss = F.mse_loss(returns, values_pred)
    entropy_loss = -torch.mean(-log_prob) if entropy is None else -torch.mean(entropy)
    loss = policy_loss + ent_coef * entropy_loss + vf_coef * value_loss
    with torch.no_grad():
        clip_fraction = torch.mean((torch.abs(ratio - 1) > clip_range).float())
        log_ratio = log_prob - old_log_prob
        approx_kl = torch.mean((torch.exp(log_ratio) - 1) - log_ratio)
        stats = torch.stack([policy_loss, value_loss, entropy_loss, clip_fraction, approx_kl])
    return loss, stats


STATS = ("policy_gradient_loss", "value_loss", "entropy_loss", "clip_fraction", "approx_kl")
"""What `ppo_loss`'s second tensor holds, in order (SB3's train/* log keys)."""
_KL = STATS.index("approx_kl")


class CompiledLossPPO(PPO):
    """stable-baselines3 PPO whose `train()` runs `ppo_loss` compiled (`compile_loss`, the
    default) or eagerly, where it is SB3's update to the bit.

    The logged values (`train/*`) are SB3's, read from the device once per update rather than
    once per minibatch.
    """

    def __init__(self, *args: Any, compile_loss: bool = True, **kwargs: Any) -> None:
        self.compile_loss = compile_loss
        self._loss: Callable[..., tuple[torch.Tensor, torch.Tensor]] | None = None
        super().__init__(*args, **kwargs)

    def _excluded_save_params(self) -> list[str]:
        # A compiled function does not pickle; it is made again on the first update after a load.
        return [*super()._excluded_save_params(), "_loss"]

    def _loss_function(self) -> Callable[..., tuple[torch.Tensor, torch.Tensor]]:
        if self._loss is None:  # __init__ (which load() calls too) sets it
            self._loss = torch.compile(ppo_loss) if self.compile_loss else ppo_loss
        return self._loss

    def _minibatch_loss(
        self, batch: RolloutBufferSamples, scalars: tuple[Any, ...]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`ppo_loss` of `batch`; `scalars` are the update's LossCoefficients as a tuple."""
        actions = batch.actions
        if isinstance(self.action_space, spaces.Discrete):
            actions = actions.long().flatten()
        args = (self.policy, batch.observations, actions, batch.old_values, batch.old_log_prob,
                batch.advantages, batch.returns, *scalars)
        loss_function = self._loss_function()
        if loss_function is ppo_loss:
            return ppo_loss(*args)
        try:
            return loss_function(*args)
        except Exception as error:  # noqa: BLE001 - e.g. no C++ compiler on this machine
            # The compiled graph only computes; nothing has changed yet, so eager can take over.
            log.warning("torch.compile of PPO's loss failed (%s: %s); this run's updates go on eagerly",
                        type(error).__name__, error)
            self._loss, self.compile_loss = ppo_loss, False
            return ppo_loss(*args)

    def train(self) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        progress = self._current_progress_remaining
        coefficients = LossCoefficients(
            clip_range=float(self.clip_range(progress)),  # type: ignore[operator]
            clip_range_vf=None if self.clip_range_vf is None else float(self.clip_range_vf(progress)),  # type: ignore[operator]
            ent_coef=float(self.ent_coef),
            vf_coef=float(self.vf_coef),
            normalize_advantage=self.normalize_advantage,
        )
        scalars = dataclasses.astuple(coefficients)  # once per update, not per minibatch
        parameters = list(self.policy.parameters())
        epoch_stats: list[torch.Tensor] = []
        all_stats: list[torch.Tensor] = []
        loss = torch.zeros(())
        continue_training = True
        for epoch in range(self.n_epochs):
            epoch_stats = []
            for batch in self.rollout_buffer.get(self.batch_size):
                loss, stats = self._minibatch_loss(batch, scalars)
                epoch_stats.append(stats)
                # SB3's early stop: its KL check comes before the step, on this minibatch.
                if self.target_kl is not None and float(stats[_KL]) > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: {float(stats[_KL]):.2f}")
                    break
                self.policy.optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(parameters, self.max_grad_norm)
                self.policy.optimizer.step()
            all_stats.extend(epoch_stats)
            self._n_updates += 1
            if not continue_training:
                break
        self._record(all_stats, epoch_stats, loss, coefficients)

    def _record(self, all_stats: list[torch.Tensor], last_epoch: list[torch.Tensor], loss: torch.Tensor,
                c: LossCoefficients) -> None:
        """SB3's train/* log entries: means over the update, approx_kl over its last epoch."""
        # float64 means, as SB3 takes them of the per-minibatch floats.
        means = torch.stack(all_stats).double().mean(dim=0).tolist() if all_stats else [float("nan")] * len(STATS)
        for name, value in zip(STATS, means):
            if name != "approx_kl":
                self.logger.record(f"train/{name}", value)
        kl = torch.stack(last_epoch)[:, _KL].double().mean().item() if last_epoch else float("nan")
        self.logger.record("train/approx_kl", kl)
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/explained_variance", explained_variance(
            self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten()))
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", torch.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", c.clip_range)
        if c.clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", c.clip_range_vf)
