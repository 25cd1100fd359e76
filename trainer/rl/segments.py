"""A segment of the agent's experience (what a query is about) and a pool of them on disk.

The recorder that cuts them from PPO's rollouts is trainer.rl.recorder."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class SegmentData:
    """k consecutive steps of one episode.

    observations (k, obs_dim), actions (k, act_dim), qpos (k, nq), qvel (k, nv): the state each
    action was taken in; true_return: the env's own reward summed, for evaluation only.
    """

    observations: np.ndarray
    actions: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    true_return: float
    env_step: int

    @property
    def n_steps(self) -> int:
        return int(self.actions.shape[0])


def stack_segments(segments: list[SegmentData]) -> tuple[np.ndarray, np.ndarray]:
    """Observations (N, k, obs_dim) and actions (N, k, act_dim) of segments of one length."""
    return np.stack([s.observations for s in segments]), np.stack([s.actions for s in segments])


def save_pool(path: Path, segments: list[SegmentData]) -> None:
    """Write candidate segments (all of one length) to an .npz file."""
    if not segments:
        np.savez(path, n=np.array(0))
        return
    np.savez(
        path,
        n=np.array(len(segments)),
        observations=np.stack([s.observations for s in segments]),
        actions=np.stack([s.actions for s in segments]),
        qpos=np.stack([s.qpos for s in segments]),
        qvel=np.stack([s.qvel for s in segments]),
        true_return=np.array([s.true_return for s in segments]),
        env_step=np.array([s.env_step for s in segments]),
    )


def load_pool(path: Path) -> list[SegmentData]:
    with np.load(path, allow_pickle=False) as data:
        if int(data["n"]) == 0:
            return []
        return [
            SegmentData(
                data["observations"][i], data["actions"][i], data["qpos"][i], data["qvel"][i],
                float(data["true_return"][i]), int(data["env_step"][i]),
            )
            for i in range(int(data["n"]))
        ]
