"""Real off-screen renders (EGL; llvmpipe without a GPU) of gymnasium MuJoCo segments."""

from __future__ import annotations

import math
from collections.abc import Iterator

import gymnasium
import mujoco
import numpy as np
import pytest

from run_settings.sections import RenderConfig
from trainer.rl.render import (
    EncodedClip,
    SegmentRenderer,
    decode_mp4,
    encode_mp4,
    frame_stride,
)

pytestmark = pytest.mark.slow  # every test here renders through MuJoCo

# Small and shadowless: enough to see the agent, cheap to render.
SMALL = RenderConfig(width=64, height=64, shadow_size=0, msaa_samples=0)


def record_segment(
    env_id: str, n_steps: int, seed: int = 0, **env_kwargs: object
) -> tuple[np.ndarray, np.ndarray]:
    """States before each of n_steps random actions: qpos (T, nq), qvel (T, nv)."""
    env = gymnasium.make(env_id, **env_kwargs)
    try:
        env.reset(seed=seed)
        env.action_space.seed(seed)
        data = env.unwrapped.data  # type: ignore[attr-defined]
        qpos, qvel = [], []
        for _ in range(n_steps):
            qpos.append(data.qpos.copy())
            qvel.append(data.qvel.copy())
            env.step(env.action_space.sample())
        return np.array(qpos), np.array(qvel)
    finally:
        env.close()


def agent_masks(sr: SegmentRenderer, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """Boolean (F, H, W): pixels that show part of the agent (any body but the world)."""
    return sr.render_body_ids(qpos, qvel) > 0


@pytest.fixture(scope="module")
def cheetah() -> Iterator[SegmentRenderer]:
    with SegmentRenderer("HalfCheetah-v5") as sr:
        yield sr


@pytest.fixture(scope="module")
def cheetah_segment() -> tuple[np.ndarray, np.ndarray]:
    return record_segment("HalfCheetah-v5", 30, seed=123)


@pytest.fixture(scope="module")
def cheetah_frames(cheetah: SegmentRenderer, cheetah_segment: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    return cheetah.render_frames(*cheetah_segment)


# -- frame rate ---------------------------------------------------------------------


def test_frame_stride_plays_in_real_time_at_most_30_fps() -> None:
    assert frame_stride(0.05, 30.0) == 1  # HalfCheetah-v5: 20 steps/s
    assert frame_stride(0.008, 30.0) == 5  # Hopper-v5: 125 steps/s -> 25 fps
    assert frame_stride(0.04, 30.0) == 1  # Swimmer-v5: 25 fps
    assert frame_stride(1 / 60, 30.0) == 2  # exactly 30 fps is allowed
    # Hopper's dt is 4 * 0.002 in floating point; that must not tip ceil() to 6.
    assert frame_stride(4 * 0.002, 25.0) == 5
    for dt in (0.05, 0.008, 0.04, 0.01, 0.002, 1 / 60, 0.3):
        k = frame_stride(dt, 30.0)
        assert (1 / dt) / k <= 30.0 + 1e-9
        assert k == 1 or (1 / dt) / (k - 1) > 30.0  # the smallest stride that fits
    with pytest.raises(ValueError):
        frame_stride(0.0, 30.0)


def test_renderer_reports_env_dt_and_clip_fps(cheetah: SegmentRenderer) -> None:
    assert cheetah.dt == pytest.approx(0.05)
    assert cheetah.stride == 1
    assert cheetah.fps == 20.0


# -- frames -------------------------------------------------------------------------


def test_render_frames_of_a_real_cheetah_segment(cheetah_frames: np.ndarray) -> None:
    frames = cheetah_frames
    assert frames.shape == (30, 256, 256, 3)
    assert frames.dtype == np.uint8
    # Not blank: every frame has real contrast (floor, sky, agent).
    assert min(float(f.std()) for f in frames) > 20.0
    # The agent moves: each frame differs from the one before.
    diffs = np.abs(frames[1:].astype(np.int16) - frames[:-1]).mean(axis=(1, 2, 3))
    assert diffs.min() > 0.2, diffs


def test_same_state_renders_the_same_frame(
    cheetah: SegmentRenderer, cheetah_segment: tuple[np.ndarray, np.ndarray], cheetah_frames: np.ndarray
) -> None:
    qpos, qvel = cheetah_segment
    again = cheetah.render_frames(qpos[[7, 7]], qvel[[7, 7]])
    np.testing.assert_array_equal(again[0], again[1])
    np.testing.assert_array_equal(again[0], cheetah_frames[7])


def test_rejects_states_of_the_wrong_shape(cheetah: SegmentRenderer) -> None:
    nq, nv = cheetah.model.nq, cheetah.model.nv
    with pytest.raises(ValueError):
        cheetah.render_frames(np.zeros((3, nq + 1)), np.zeros((3, nv)))
    with pytest.raises(ValueError):
        cheetah.render_frames(np.zeros((3, nq)), np.zeros((2, nv)))
    with pytest.raises(ValueError):
        cheetah.render_frames(np.zeros((0, nq)), np.zeros((0, nv)))


def test_tracking_camera_keeps_a_far_moved_cheetah_in_frame(
    cheetah: SegmentRenderer, cheetah_segment: tuple[np.ndarray, np.ndarray], cheetah_frames: np.ndarray
) -> None:
    qpos, qvel = cheetah_segment
    idx = [0, 15, 29]
    moved = qpos[idx].copy()
    moved[:, 0] += 20.0  # rootx: 20 m further along the track

    near = agent_masks(cheetah, qpos[idx], qvel[idx])
    far = agent_masks(cheetah, moved, qvel[idx])
    # The agent is plainly visible, and roughly in the middle of the frame.
    h, w = near.shape[1:]
    for mask in far:
        assert mask.mean() > 0.01
        ys, xs = np.nonzero(mask)
        assert abs(xs.mean() - w / 2) < w / 4 and abs(ys.mean() - h / 2) < h / 4
    # The camera moved with it: the agent covers the same pixels as before the move.
    iou = (near & far).sum(axis=(1, 2)) / (near | far).sum(axis=(1, 2))
    assert iou.min() > 0.95, iou
    # ... and looks the same there in the RGB clip frames (shadows included: the
    # light follows the agent, else the shadow map misses it out there).
    far_rgb = cheetah.render_frames(moved, qvel[idx])
    near_rgb = cheetah_frames[idx]
    for i in range(len(idx)):
        both = near[i] & far[i]
        diff = np.abs(far_rgb[i].astype(np.int16) - near_rgb[i])[both].mean()
        assert diff < 2.0, diff


@pytest.mark.parametrize("env_id", ["Walker2d-v5", "Swimmer-v5", "Ant-v5"])
def test_other_envs_keep_the_agent_in_frame(env_id: str) -> None:
    qpos, qvel = record_segment(env_id, 12, seed=1)
    qpos[:, 0] += 20.0  # first qpos entry is the root's x for all of these
    with SegmentRenderer(env_id, config=SMALL) as sr:
        frames = sr.render_frames(qpos, qvel)
        assert frames.shape == (sr.n_frames(12), 64, 64, 3)
        assert frames.std() > 10.0
        masks = agent_masks(sr, qpos[:: sr.stride], qvel[:: sr.stride])
    assert masks.mean(axis=(1, 2)).min() > 0.005


# -- clips --------------------------------------------------------------------------


def _top_level_boxes(data: bytes) -> list[str]:
    """Box types at the top level of an MP4 (ISO BMFF) file, in order."""
    boxes, pos = [], 0
    while pos + 8 <= len(data):
        size = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8].decode("latin-1")
        if size == 1:  # 64-bit size follows
            size = int.from_bytes(data[pos + 8 : pos + 16], "big")
        elif size == 0:  # box runs to the end of the file
            size = len(data) - pos
        assert size >= 8
        boxes.append(kind)
        pos += size
    assert pos == len(data)
    return boxes


def test_render_clip_gives_a_streamable_h264_mp4(
    cheetah: SegmentRenderer, cheetah_segment: tuple[np.ndarray, np.ndarray], cheetah_frames: np.ndarray
) -> None:
    clip = cheetah.render_clip(*cheetah_segment)
    assert isinstance(clip, EncodedClip)
    assert (clip.n_frames, clip.width, clip.height, clip.fps) == (30, 256, 256, 20.0)
    assert clip.mime_type == "video/mp4"
    assert clip.duration_s == pytest.approx(1.5)
    assert clip.video[4:8] == b"ftyp"
    boxes = _top_level_boxes(clip.video)
    assert boxes[0] == "ftyp"
    assert boxes.index("moov") < boxes.index("mdat")  # +faststart
    assert b"avc1" in clip.video  # H.264 sample entry

    decoded = decode_mp4(clip.video)
    assert decoded.shape == (30, 256, 256, 3)
    assert decoded.dtype == np.uint8
    # Lossy, but the same pictures.
    err = np.abs(decoded.astype(np.int16) - cheetah_frames).mean()
    assert err < 6.0, err


def test_encode_mp4_checks_its_input() -> None:
    frames = np.zeros((4, 16, 16, 3), dtype=np.uint8)
    assert decode_mp4(encode_mp4(frames, 25.0)).shape == (4, 16, 16, 3)
    with pytest.raises(ValueError):
        encode_mp4(np.zeros((4, 15, 16, 3), dtype=np.uint8), 25.0)  # odd height
    with pytest.raises(ValueError):
        encode_mp4(frames.astype(np.float32), 25.0)
    with pytest.raises(ValueError):
        encode_mp4(frames[:0], 25.0)


def test_hopper_segment_renders_every_fifth_step_at_25_fps() -> None:
    n_steps = 188
    qpos, qvel = record_segment("Hopper-v5", n_steps, seed=5, terminate_when_unhealthy=False)
    with SegmentRenderer("Hopper-v5", config=SMALL) as sr:
        assert sr.stride == 5
        assert sr.fps == 25.0
        frames = sr.render_frames(qpos, qvel)
        assert frames.shape == (math.ceil(n_steps / 5), 64, 64, 3)
        # Frame i is step 5 * i.
        np.testing.assert_array_equal(frames[3], sr.render_frames(qpos[15:16], qvel[15:16])[0])
        clip = sr.render_clip(qpos, qvel)
    assert (clip.n_frames, clip.fps) == (38, 25.0)
    assert decode_mp4(clip.video).shape == (38, 64, 64, 3)


# -- lifetime -----------------------------------------------------------------------


def test_one_gl_context_for_many_clips_and_none_after_close(monkeypatch: pytest.MonkeyPatch) -> None:
    open_contexts: set[int] = set()
    made: list[int] = []

    class CountingRenderer(mujoco.Renderer):  # the real renderer, counted
        def __init__(self, *args: object, **kwargs: object) -> None:
            super().__init__(*args, **kwargs)  # type: ignore[arg-type]
            made.append(id(self))
            open_contexts.add(id(self))

        def close(self) -> None:
            open_contexts.discard(id(self))
            super().close()

    monkeypatch.setattr(mujoco, "Renderer", CountingRenderer)
    qpos, qvel = record_segment("HalfCheetah-v5", 3)
    sr = SegmentRenderer("HalfCheetah-v5", config=SMALL)
    for _ in range(10):
        clip = sr.render_clip(qpos, qvel)
        sr.render_body_ids(qpos, qvel)
    assert clip.n_frames == 3
    assert len(made) == 1 and len(open_contexts) == 1
    with sr:  # leaving the block closes it
        pass
    assert sr.closed
    assert not open_contexts
    sr.close()  # idempotent
    with pytest.raises(RuntimeError):
        sr.render_frames(qpos, qvel)


def test_hopper_floor_is_drawn_coarser_with_the_same_picture(monkeypatch: pytest.MonkeyPatch) -> None:
    """Hopper-v5's floor grid of 0.125 m squares cost 2.25x a frame; 2 m squares look the same."""
    import trainer.rl.render as render

    qpos, qvel = record_segment("Hopper-v5", 40, seed=2, terminate_when_unhealthy=False)
    config = RenderConfig(width=128, height=128)
    with SegmentRenderer("Hopper-v5", config=config) as sr:
        planes = sr.model.geom_type == int(mujoco.mjtGeom.mjGEOM_PLANE)
        assert planes.any() and np.all(sr.model.geom_size[planes, 2] >= 2.0)
        coarse = sr.render_frames(qpos, qvel)
    monkeypatch.setattr(render, "_MIN_PLANE_GRID_M", 0.0)
    with SegmentRenderer("Hopper-v5", config=config) as sr:
        assert np.allclose(sr.model.geom_size[planes, 2], 0.125)  # as hopper.xml declares it
        shipped = sr.render_frames(qpos, qvel)
    assert np.abs(coarse.astype(int) - shipped.astype(int)).max() <= 3
    # The env that simulates is its own: its floor is as declared.
    env = gymnasium.make("Hopper-v5")
    assert np.allclose(env.unwrapped.model.geom_size[planes, 2], 0.125)  # type: ignore[attr-defined]
    env.close()
