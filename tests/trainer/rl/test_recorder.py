"""Cutting experience into segments with the states to re-render them (trainer.rl.recorder), and
keeping a pool of them on disk (trainer.rl.segments)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from app.arrays import array_from_bytes, array_to_bytes
from app.environments import segment_steps_for
from trainer.rl.envs import env_dt, make_vec_env
from trainer.rl.recorder import SegmentRecorder


def test_segment_length_in_seconds_follows_the_env_dt() -> None:
    assert segment_steps_for(1.5, env_dt("HalfCheetah-v5")) == 30
    assert segment_steps_for(1.5, env_dt("Hopper-v5")) == 188


def run_recorder(steps: int, segment_steps: int, pool_size: int = 100) -> SegmentRecorder:
    recorder = SegmentRecorder(make_vec_env("HalfCheetah-v5", {}, seed=3), segment_steps=segment_steps, pool_size=pool_size)
    recorder.reset()
    rng = np.random.default_rng(0)
    for _ in range(steps):
        recorder.step_async(rng.uniform(-1, 1, size=(1, 6)).astype(np.float32))
        recorder.step_wait()
    return recorder


def test_recorder_cuts_consecutive_segments_with_true_returns() -> None:
    recorder = run_recorder(steps=95, segment_steps=30)
    assert len(recorder.pool) == 3
    for segment in recorder.pool:
        assert segment.observations.shape == (30, 17)
        assert segment.actions.shape == (30, 6)
        assert segment.qpos.shape == (30, 9) and segment.qvel.shape == (30, 9)
        assert np.isfinite(segment.true_return)
    assert [s.env_step for s in recorder.pool] == [30, 60, 90]
    recorder.close()


def test_stored_states_reproduce_the_observations() -> None:
    """qpos/qvel are the state each action was taken in: setting them gives back that observation."""
    recorder = run_recorder(steps=30, segment_steps=30)
    (segment,) = recorder.pool
    env = gym.make("HalfCheetah-v5")
    env.reset(seed=0)
    for t in (0, 17, 29):
        env.unwrapped.set_state(segment.qpos[t], segment.qvel[t])
        np.testing.assert_allclose(env.unwrapped._get_obs(), segment.observations[t], rtol=1e-5, atol=1e-5)
    env.close()
    recorder.close()


def test_segments_do_not_cross_episode_ends() -> None:
    # HalfCheetah truncates at 1000 steps; 1000 is not a multiple of 300, so the tail is dropped.
    recorder = run_recorder(steps=1300, segment_steps=300)
    assert [s.env_step for s in recorder.pool] == [300, 600, 900, 1300]
    recorder.close()


def test_pool_is_bounded_and_take_removes() -> None:
    recorder = run_recorder(steps=200, segment_steps=10, pool_size=5)
    assert len(recorder.pool) == 5
    steps = [s.env_step for s in recorder.pool]
    offset, newest = recorder.newest(2)
    assert offset == 3 and [s.env_step for s in newest] == steps[3:]
    assert recorder.newest(50)[0] == 0 and len(recorder.newest(50)[1]) == 5
    taken = recorder.take([3, 0])
    assert [s.env_step for s in taken] == [steps[3], steps[0]]
    assert [s.env_step for s in recorder.pool] == [steps[1], steps[2], steps[4]]
    recorder.close()


def test_array_bytes_round_trip() -> None:
    array = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.testing.assert_array_equal(array_from_bytes(array_to_bytes(array)), array)


def test_pool_round_trips_through_a_file(tmp_path) -> None:
    from trainer.rl.segments import load_pool, save_pool

    recorder = run_recorder(steps=60, segment_steps=20)
    save_pool(tmp_path / "pool.npz", list(recorder.pool))
    loaded = load_pool(tmp_path / "pool.npz")
    assert [s.env_step for s in loaded] == [s.env_step for s in recorder.pool]
    for a, b in zip(loaded, recorder.pool):
        np.testing.assert_array_equal(a.qpos, b.qpos)
        assert a.true_return == b.true_return
    save_pool(tmp_path / "empty.npz", [])
    assert load_pool(tmp_path / "empty.npz") == []
    recorder.close()


def test_each_env_of_a_vec_env_gets_its_own_segments() -> None:
    # 45-step episodes: each env cuts steps 1-20 and 21-40, drops 41-45, then starts afresh.
    venv = make_vec_env("HalfCheetah-v5", {"max_episode_steps": 45}, seed=3, n_envs=2)
    recorder = SegmentRecorder(venv, segment_steps=20, pool_size=100)
    recorder.reset()
    rng = np.random.default_rng(0)
    for _ in range(70):
        recorder.step_async(rng.uniform(-1, 1, size=(2, 6)).astype(np.float32))
        recorder.step_wait()
    # Both envs cut at the same steps; steps_seen counts both envs' steps.
    assert [s.env_step for s in recorder.pool] == [40, 40, 80, 80, 130, 130]
    env = gym.make("HalfCheetah-v5")
    env.reset(seed=0)
    for segment in recorder.pool:
        for t in (0, 19):
            env.unwrapped.set_state(segment.qpos[t], segment.qvel[t])
            np.testing.assert_allclose(env.unwrapped._get_obs(), segment.observations[t], rtol=1e-5, atol=1e-5)
    first_env, second_env = recorder.pool[0], recorder.pool[1]
    assert not np.allclose(first_env.observations, second_env.observations)  # seeded apart
    env.close()
    recorder.close()
