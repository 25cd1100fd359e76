"""Set-up that the test suite and the benchmarks share (neither imports the other's): a free
loopback port, scratch space in memory, and a real segment of random behaviour to render clips from."""

from __future__ import annotations

import os
import shutil
import socket
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the trainer's imports (torch, stable-baselines3) only for who records a segment
    from trainer.rl.segments import SegmentData


def memory_dir(min_free_bytes: int = 4 << 30) -> str | None:
    """/dev/shm where it exists, is writable and has room, else None (the system's temp dir).
    Throwaway databases and test files written there cost no disk I/O: on this machine's disk,
    mounted with `discard`, deleting a test run's files took minutes (docs/layout.md)."""
    shm = Path("/dev/shm")
    if not (shm.is_dir() and os.access(shm, os.W_OK)):
        return None
    return str(shm) if shutil.disk_usage(shm).free >= min_free_bytes else None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def record_segment(env_id: str = "HalfCheetah-v5", steps: int = 30, seed: int = 0) -> SegmentData:
    """A real segment of random behaviour, with the states to re-render it."""
    import numpy as np

    from app.environments import make_env, mujoco_model_data
    from trainer.rl.segments import SegmentData

    env = make_env(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    rows = []
    total = 0.0
    for _ in range(steps):
        data = mujoco_model_data(env)[1]
        qpos, qvel = data.qpos.copy(), data.qvel.copy()
        action = env.action_space.sample()
        next_obs, reward, *_ = env.step(action)
        rows.append((obs, action, qpos, qvel))
        total += float(reward)
        obs = next_obs
    env.close()
    o, a, p, v = (np.stack(x) for x in zip(*rows))
    return SegmentData(o.astype(np.float32), a.astype(np.float32), p, v, total, env_step=steps)
