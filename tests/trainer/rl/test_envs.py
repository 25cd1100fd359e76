"""DeepMind Control's tasks as the trainer sees them: flat observations, the raw MuJoCo state,
segments with the paper's reward and clips rendered like gymnasium's tasks."""

from __future__ import annotations

import numpy as np
import pytest

from app.environments import make_env, mujoco_model_data, segment_steps_for
from research.harness import record_segment
from run_settings.sections import RenderConfig, default_ppo_preset, ppo_config
from trainer.rl.envs import env_dt, make_vec_env
from trainer.rl.recorder import SegmentRecorder
from trainer.rl.render import SegmentRenderer

WALKER = "dm_control/walker-walk-v0"


def test_walker_observations_come_flat_and_its_state_is_the_envs_own() -> None:
    env = make_env(WALKER)
    assert env.observation_space.shape == (24,)  # height 1 + orientations 14 + velocity 9
    obs, _ = env.reset(seed=0)
    assert obs.shape == (24,)
    model, data = mujoco_model_data(env)
    assert (model.nq, model.nv) == (9, 9)
    before = data.qpos.copy()
    for _ in range(5):
        env.step(env.action_space.sample())
    # The live state, not a copy: the steps moved it, and a reset keeps the same MjData.
    assert not np.allclose(before, data.qpos)
    env.reset(seed=1)
    assert mujoco_model_data(env)[1] is data
    env.close()


def test_walker_steps_are_a_fortieth_of_a_second() -> None:
    assert env_dt(WALKER) == pytest.approx(0.025)
    assert segment_steps_for(1.25, env_dt(WALKER)) == 50  # the paper's 50-step segment


def test_walker_segments_pay_at_most_one_a_step() -> None:
    recorder = SegmentRecorder(make_vec_env(WALKER, {}, seed=0, n_envs=2), segment_steps=50, pool_size=10)
    recorder.reset()
    rng = np.random.default_rng(0)
    for _ in range(100):
        recorder.step_async(rng.uniform(-1, 1, size=(2, 6)).astype(np.float32))
        recorder.step_wait()
    assert len(recorder.pool) == 4
    for segment in recorder.pool:
        assert segment.observations.shape == (50, 24) and segment.qpos.shape == (50, 9)
        assert 0.0 <= segment.true_return <= 50.0
    recorder.close()


@pytest.mark.slow
def test_a_walker_segment_renders_as_a_clip_of_its_own_length() -> None:
    segment = record_segment(WALKER, steps=50, seed=0)
    with SegmentRenderer(WALKER, config=RenderConfig(width=64, height=64)) as renderer:
        clip = renderer.render_clip(segment.qpos, segment.qvel)
        frames = renderer.render_frames(segment.qpos, segment.qvel)
    assert clip.duration_s == pytest.approx(1.25)
    assert frames.shape == (clip.n_frames, 64, 64, 3)
    # The walker is in the picture and moves: frames differ from each other.
    assert frames.std() > 10.0 and np.abs(frames[0].astype(int) - frames[-1]).mean() > 1.0


def test_deepmind_control_takes_the_papers_ppo_settings() -> None:
    assert default_ppo_preset(WALKER) == "bpref-dmc"
    config = ppo_config(WALKER)
    assert (config.n_steps, config.n_envs, config.learning_rate) == (16_000, 32, 5e-5)
    assert default_ppo_preset("HalfCheetah-v5") == "zoo-halfcheetah"
