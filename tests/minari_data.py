"""Small Minari datasets the tests make themselves (nothing is downloaded): a few episodes of random
actions in a gymnasium MuJoCo env, with or without the states in their infos, with or without
the seed each episode was reset with."""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np


@contextmanager
def minari_root(root: Path) -> Iterator[None]:
    """MINARI_DATASETS_PATH set to `root` for the block, as it was after."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def make_dataset(
    root: Path, dataset_id: str, *, env_id: str = "HalfCheetah-v5", episodes: int = 4, steps: int = 100,
    states: bool = True, seeded: bool = True, action_scale: float = 1.0, seed: int = 0,
) -> Path:  # fmt: skip
    """A dataset of `episodes` episodes of at most `steps` random actions, in the Minari root `root`;
    returns its folder.

    `states`: the MuJoCo state of each observation in the infos (`qpos`, `qvel`); `seeded`: each
    episode's reset seed recorded (seed + its index); `action_scale`: the env is given the
    actions scaled by it, while the dataset keeps them as drawn (a replay then goes elsewhere).
    The same arguments make the same episodes.
    """
    import gymnasium
    import minari
    from minari.data_collector import EpisodeBuffer

    env = gymnasium.make(env_id, max_episode_steps=steps)
    env.action_space.seed(seed)
    data = env.unwrapped.data  # type: ignore[attr-defined]
    buffers = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        observations, actions, rewards, terminations, truncations = [obs], [], [], [], []
        qpos, qvel = [data.qpos.copy()], [data.qvel.copy()]
        while True:
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action * action_scale)
            observations.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            terminations.append(terminated)
            truncations.append(truncated)
            qpos.append(data.qpos.copy())
            qvel.append(data.qvel.copy())
            if terminated or truncated:
                break
        buffers.append(EpisodeBuffer(
            seed=seed + episode if seeded else None, observations=np.array(observations), actions=np.array(actions),
            rewards=np.array(rewards), terminations=np.array(terminations), truncations=np.array(truncations),
            infos={"qpos": np.array(qpos), "qvel": np.array(qvel)} if states else None,
        ))  # fmt: skip
    with minari_root(root), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the metadata Minari asks for: author, code link
        minari.create_dataset_from_buffers(
            dataset_id=dataset_id, buffer=buffers, env=env, algorithm_name="random actions (tests)",
            description="Random actions, made by the tests.",
        )  # fmt: skip
    env.close()
    return root / dataset_id
