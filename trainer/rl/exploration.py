"""Exploring before the first labels: a state-entropy reward (BPref's unsupervised pre-training).

Before any label the reward model is untrained and its r̂ is noise: PPO learns whatever that
noise rewards, and the first queries all show the few behaviours it led to. On the paper's
walker-walk an untrained walker lies on the ground, every segment earns under a tenth of its
most, and with the paper's evenly divided classes every first rating is class 0 (docs/
benchmarks.md, "Learning"). For a run's first `RunConfig.unsupervised_steps` env steps the
learner is instead rewarded for reaching states unlike the others it reached: each state's
reward is its distance to its k-th nearest neighbour, the particle estimate of state entropy,
so the policy learns to move about and the first queries span more kinds of behaviour.
"""

from __future__ import annotations

import numpy as np
import torch

K_NEIGHBOURS = 5
"""BPref's k."""

_BLOCK_ROWS = 1024
"""Rows of the distance matrix computed at once: 1,024 × 4,096 floats is 16 MiB."""


def state_entropy_reward(obs: np.ndarray, actions: np.ndarray, *, k: int = K_NEIGHBOURS) -> np.ndarray:
    """(N, obs_dim), (N, act_dim) -> (N,) float32: each observation's Euclidean distance to its
    k-th nearest neighbour among the N (itself not counted); the actions are not used.

    A RewardFn (trainer.rl.learned_reward): the relabelling buffer hands it one chunk of a
    rollout at a time, so the neighbours are the states of the same `CHUNK_STEPS` steps of every
    env. With fewer than k + 1 states, the farthest other state counts; one state alone earns 0.
    """
    states = torch.as_tensor(np.asarray(obs, dtype=np.float32))
    n = states.shape[0]
    if n < 2:
        return np.zeros(n, dtype=np.float32)
    rank = min(k, n - 1) + 1  # the state itself is its own nearest, at distance 0
    with torch.inference_mode():
        distances = [
            torch.cdist(states[start : start + _BLOCK_ROWS], states).kthvalue(rank, dim=1).values
            for start in range(0, n, _BLOCK_ROWS)
        ]
        return torch.cat(distances).numpy().astype(np.float32)
