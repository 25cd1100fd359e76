"""Off-screen re-rendering of stored MuJoCo segments into short H.264 clips.

A segment is stored as its states: ``qpos`` of shape (T, nq) and ``qvel`` of shape
(T, nv), one row per env step. :class:`SegmentRenderer` puts each state into the
env's own ``MjData``, renders it with ``mujoco.Renderer`` (EGL; llvmpipe on CPU) from a
camera that tracks the agent, and :func:`encode_mp4` turns the frames into an MP4
that browsers play. Clips play in real time: every ``stride``-th step is rendered so
that the frame rate stays at or below ``RenderConfig.max_fps``.
"""

from __future__ import annotations

import io
import math
import os
import tempfile
from dataclasses import dataclass
from fractions import Fraction
from types import TracebackType
from typing import Any

# MuJoCo picks its GL backend when first imported; keep an explicit user choice.
os.environ.setdefault("MUJOCO_GL", "egl")

import av  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from app.environments import make_env, mujoco_model_data  # noqa: E402
from run_settings.sections import RenderConfig  # noqa: E402

__all__ = [
    "EncodedClip",
    "SegmentRenderer",
    "decode_mp4",
    "encode_mp4",
    "frame_stride",
]

# x264's own default quality; a 256x256 clip of 30-45 frames comes out at ~20 KB.
_X264_CRF = 23
# 0.6x the encoding time of x264's default preset (medium) for about 8% more bytes.
X264_PRESET = "veryfast"
# Side of the squares a floor plane is drawn with (see SegmentRenderer.__init__).
_MIN_PLANE_GRID_M = 2.0


@dataclass(frozen=True)
class EncodedClip:
    """An encoded clip: H.264 MP4 (yuv420p, ``moov`` before ``mdat`` for streaming)."""

    video: bytes
    fps: float
    n_frames: int
    width: int
    height: int
    mime_type: str = "video/mp4"

    @property
    def duration_s(self) -> float:
        """Play time in seconds."""
        return self.n_frames / self.fps


def frame_stride(dt: float, max_fps: float) -> int:
    """Render every k-th step so the clip plays in real time at <= max_fps: k = ceil((1/dt)/max_fps).

    HalfCheetah-v5 (dt 0.05) -> 1 (20 fps); Hopper-v5 (dt 0.008) -> 5 (25 fps).
    """
    if not dt > 0 or not max_fps > 0:
        raise ValueError(f"dt and max_fps must be > 0, got dt={dt}, max_fps={max_fps}")
    # dt is frame_skip * timestep in floating point (0.008 -> 1/dt = 124.99999999999999
    # or 125.00000000000001); rounding keeps an exact ratio from tipping ceil() over.
    return max(1, math.ceil(round((1.0 / dt) / max_fps, 9)))


def _stride_fps(dt: float, stride: int) -> float:
    # Rounded so that fps is the 20.0 / 25.0 people expect, not 24.999999999999996.
    return round((1.0 / dt) / stride, 6)


def encode_mp4(frames: np.ndarray, fps: float, *, preset: str = X264_PRESET) -> bytes:
    """Encode frames (F, H, W, 3) uint8 RGB as H.264 MP4 (libx264, yuv420p, +faststart).

    In-process through PyAV (FFmpeg's libraries): starting an ``ffmpeg`` program per clip
    cost about 100 ms, a third of a clip's budget. H and W must be even. ``+faststart``
    moves the ``moov`` atom to the front so a browser can start playing before the whole
    file arrived; the muxer does that with a second pass over a seekable file, hence the
    temporary file. ``preset`` is x264's speed/size trade-off (benchmarks compare them).
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] == 0:
        raise ValueError(f"frames must have shape (F>0, H, W, 3), got {frames.shape}")
    if frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8, got {frames.dtype}")
    n, h, w, _ = frames.shape
    if h % 2 or w % 2:
        raise ValueError(f"H.264 yuv420p needs even frame sizes, got {w}x{h}")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    with tempfile.TemporaryDirectory(prefix="clip-") as tmp:
        path = os.path.join(tmp, "clip.mp4")
        with av.open(path, mode="w", format="mp4", options={"movflags": "+faststart"}) as out:
            stream = out.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
            stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
            # One thread: clips are made beside the learner, and x264's own pool would
            # take a core from it for a few milliseconds of gain.
            stream.options = {"preset": preset, "crf": str(_X264_CRF), "threads": "1"}
            for frame in frames:
                out.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")))
            out.mux(stream.encode(None))  # flush the encoder's delayed frames
        with open(path, "rb") as f:
            return f.read()


def decode_mp4(data: bytes) -> np.ndarray:
    """Decode an MP4 into frames (F, H, W, 3) uint8 RGB (for tests and benchmarks)."""
    with av.open(io.BytesIO(data), mode="r") as container:
        stream = container.streams.video[0]
        frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
        if not frames:
            return np.empty((0, stream.height, stream.width, 3), dtype=np.uint8)
    return np.stack(frames)


class SegmentRenderer:
    """Re-renders stored segments of one gymnasium MuJoCo env off-screen.

    Reuse one per run: it owns one GL context (creating contexts is slow) and frees it
    in :meth:`close` (or on leaving a ``with`` block). Not thread-safe: use it from one
    thread at a time.

    The camera tracks the agent (``mjCAMERA_TRACKING``) on the body the env's
    ``default_camera_config`` names (``trackbodyid``, else body 1, the root body), with
    its distance / elevation / azimuth. MuJoCo's tracking camera sets ``lookat`` to the
    tracked subtree's centre of mass on every frame, so a configured ``lookat`` has no
    effect. Envs without a ``distance`` (Swimmer-v5) get one from the agent's size.
    Lights fixed in the world are made to follow the agent so shadows stay drawn.
    """

    def __init__(
        self,
        env_id: str,
        env_kwargs: dict[str, Any] | None = None,
        config: RenderConfig = RenderConfig(),
    ) -> None:
        self._config = config
        self._renderer: mujoco.Renderer | None = None
        self._env = make_env(env_id, env_kwargs)
        try:
            unwrapped = self._env.unwrapped
            self._model, self._data = mujoco_model_data(self._env)
            self._dt = float(unwrapped.dt)  # type: ignore[attr-defined]
            self._stride = frame_stride(self._dt, config.max_fps)
            self._fps = _stride_fps(self._dt, self._stride)

            model = self._model
            # The GL context copies these when it is made, so set them first. The
            # model belongs to our private env, so changing it affects nobody else.
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, config.width)
            model.vis.global_.offheight = max(model.vis.global_.offheight, config.height)
            model.vis.quality.shadowsize = config.shadow_size
            model.vis.quality.offsamples = config.msaa_samples
            # Directional-light shadows are only drawn in a box around the light's
            # position; with the envs' lights fixed at the origin a cheetah 20 m down
            # the track loses its shadows. Lights fixed in the world follow the model's
            # centre of mass instead (their direction stays fixed).
            world_fixed = (model.light_bodyid == 0) & (model.light_mode == int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED))
            model.light_mode[world_fixed] = int(mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)
            # A plane is drawn as a grid of squares of its third size: Hopper-v5's 0.125 m floor
            # is 320 x 320 squares a frame, which made its frames 2.25x HalfCheetah's on
            # llvmpipe; 2 m squares give the same picture (within 2/255) at HalfCheetah's cost.
            # Drawing only: planes collide as infinite planes whatever their size.
            planes = model.geom_type == int(mujoco.mjtGeom.mjGEOM_PLANE)
            model.geom_size[planes, 2] = np.maximum(model.geom_size[planes, 2], _MIN_PLANE_GRID_M)

            # Initial state (qpos0), so the default camera distance sees the agent's rest pose.
            mujoco.mj_forward(model, self._data)
            self._camera_settings = self._camera_settings_from_env(unwrapped)

            self._renderer = mujoco.Renderer(model, height=config.height, width=config.width)
            flags = self._renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = config.shadow_size > 0
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = config.reflections
        except BaseException:
            self.close()
            raise

    # -- camera -------------------------------------------------------------------

    def _camera_settings_from_env(self, unwrapped: Any) -> dict[str, Any]:
        """The env's ``default_camera_config`` (what ``env.render()`` applies), completed."""
        mujoco_renderer = getattr(unwrapped, "mujoco_renderer", None)
        cfg = dict(getattr(mujoco_renderer, "default_cam_config", None) or {})
        track = int(cfg.get("trackbodyid", 1))
        if not 0 < track < self._model.nbody:
            track = 1  # 0 is the world body, which never moves
        cfg["trackbodyid"] = track
        # Settings that would undo tracking; the rest (azimuth, elevation, ...) apply as given.
        for key in ("type", "fixedcamid", "lookat"):
            cfg.pop(key, None)
        if "distance" not in cfg:
            cfg["distance"] = self._default_distance(track)
        return cfg

    def _default_distance(self, track: int) -> float:
        """Twice the size of the tracked body's tree: whole agent in a 45-degree view."""
        model, data = self._model, self._data
        root = model.body_rootid[track]
        geoms = [g for g in range(model.ngeom) if model.body_rootid[model.geom_bodyid[g]] == root]
        if not geoms:
            return float(model.stat.extent)
        centres = data.geom_xpos[geoms]
        radii = model.geom_rbound[geoms][:, None]
        size = float(np.max((centres + radii).max(axis=0) - (centres - radii).min(axis=0)))
        return max(2.0 * size, 1.0)

    @property
    def camera(self) -> mujoco.MjvCamera:
        """A fresh copy of the tracking camera that clips are rendered from."""
        cam = mujoco.MjvCamera()
        mujoco.mjv_defaultCamera(cam)
        for key, value in self._camera_settings.items():
            if isinstance(value, (np.ndarray, list, tuple)):
                getattr(cam, key)[:] = value
            else:
                setattr(cam, key, value)
        cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        return cam

    # -- properties ---------------------------------------------------------------

    @property
    def config(self) -> RenderConfig:
        return self._config

    @property
    def model(self) -> mujoco.MjModel:
        """The env's model (nq = ``model.nq``, nv = ``model.nv``)."""
        return self._model

    @property
    def dt(self) -> float:
        """Env time step in seconds (``frame_skip * timestep``)."""
        return self._dt

    @property
    def stride(self) -> int:
        """Every ``stride``-th step of a segment becomes a frame."""
        return self._stride

    @property
    def fps(self) -> float:
        """Clip frame rate, (1/dt)/stride: the clip plays in real time."""
        return self._fps

    def n_frames(self, n_steps: int) -> int:
        """Frames for a segment of ``n_steps`` states: ceil(n_steps / stride)."""
        return -(-n_steps // self._stride)

    # -- rendering ----------------------------------------------------------------

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> mujoco.MjData:
        """Put one state (qpos (nq,), qvel (nv,)) into the env's data and recompute kinematics."""
        self._data.qpos[:] = qpos
        self._data.qvel[:] = qvel
        mujoco.mj_forward(self._model, self._data)
        return self._data

    def _check_states(self, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qpos = np.asarray(qpos, dtype=np.float64)
        qvel = np.asarray(qvel, dtype=np.float64)
        nq, nv = self._model.nq, self._model.nv
        if qpos.ndim != 2 or qpos.shape[1] != nq:
            raise ValueError(f"qpos must have shape (T, {nq}), got {qpos.shape}")
        if qvel.ndim != 2 or qvel.shape[1] != nv:
            raise ValueError(f"qvel must have shape (T, {nv}), got {qvel.shape}")
        if qpos.shape[0] != qvel.shape[0] or qpos.shape[0] == 0:
            raise ValueError(f"qpos and qvel need the same T > 0, got {qpos.shape[0]} and {qvel.shape[0]}")
        return qpos, qvel

    def render_frames(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Render a segment: qpos (T, nq), qvel (T, nv) -> frames (F, H, W, 3) uint8.

        F = ceil(T / stride): steps 0, stride, 2*stride, ...
        """
        renderer = self._require_open()
        qpos, qvel = self._check_states(qpos, qvel)
        steps = range(0, qpos.shape[0], self._stride)
        cfg = self._config
        frames = np.empty((len(steps), cfg.height, cfg.width, 3), dtype=np.uint8)
        camera = self.camera
        for i, t in enumerate(steps):
            self.set_state(qpos[t], qvel[t])
            renderer.update_scene(self._data, camera)
            renderer.render(out=frames[i])
        return frames

    def render_body_ids(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Which body each pixel shows, from the clip camera: qpos (T, nq), qvel (T, nv)
        -> (F, H, W) int32 body ids, -1 where no geom is hit (the same frames as
        :meth:`render_frames`). For checking framing in tests and benchmarks."""
        renderer = self._require_open()
        qpos, qvel = self._check_states(qpos, qvel)
        steps = range(0, qpos.shape[0], self._stride)
        cfg = self._config
        out = np.empty((len(steps), cfg.height, cfg.width), dtype=np.int32)
        geom = int(mujoco.mjtObj.mjOBJ_GEOM)
        camera = self.camera
        renderer.enable_segmentation_rendering()
        try:
            for i, t in enumerate(steps):
                self.set_state(qpos[t], qvel[t])
                renderer.update_scene(self._data, camera)
                ids = renderer.render()  # (H, W, 2): object id, object type
                is_geom = ids[..., 1] == geom
                out[i] = np.where(is_geom, self._model.geom_bodyid[np.where(is_geom, ids[..., 0], 0)], -1)
        finally:
            renderer.disable_segmentation_rendering()
        return out

    def render_clip(self, qpos: np.ndarray, qvel: np.ndarray) -> EncodedClip:
        """Render a segment (qpos (T, nq), qvel (T, nv)) and encode it as an MP4 clip."""
        frames = self.render_frames(qpos, qvel)
        return EncodedClip(
            video=encode_mp4(frames, self._fps),
            fps=self._fps,
            n_frames=int(frames.shape[0]),
            width=self._config.width,
            height=self._config.height,
        )

    # -- lifetime -----------------------------------------------------------------

    def _require_open(self) -> mujoco.Renderer:
        if self._renderer is None:
            raise RuntimeError("SegmentRenderer is closed")
        return self._renderer

    @property
    def closed(self) -> bool:
        return self._renderer is None

    def close(self) -> None:
        """Free the GL context and close the env. Safe to call more than once."""
        renderer, self._renderer = getattr(self, "_renderer", None), None
        if renderer is not None:
            renderer.close()
        env, self._env = getattr(self, "_env", None), None
        if env is not None:
            env.close()

    def __enter__(self) -> SegmentRenderer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        # A forgotten close() must not keep a GL context alive for the whole run.
        try:
            self.close()
        except Exception:
            pass
