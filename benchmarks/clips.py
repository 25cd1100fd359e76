"""Clip pipeline: milliseconds to turn a stored segment into an MP4 clip, on one core.

    .venv/bin/python -m benchmarks.clips [--quick] [--repeats 5] [--write-docs]

One clip is what the trainer's clip process makes per query: a 1.5 s HalfCheetah-v5 segment
(30 env steps, 30 frames at 20 fps) restored state by state into MuJoCo, rendered off-screen
(EGL; Mesa llvmpipe without a GPU) and encoded as H.264 MP4 (``SegmentRenderer.render_frames``
then ``encode_mp4``, which is what ``render_clip`` does). Baselines in the same run: the
render-only floor (restore + render, no encode), real time (clip seconds per second; target
>= 5x on one core) and the default ``RenderConfig``. A grid of settings (shadow map
0/512/1024/2048, MSAA 0/4, 256/384 px) is measured interleaved with the default, and one frame
of each is written to ``docs/render-settings/<name>.png``.

Encoders, on the default's frames, interleaved: ``encode_mp4`` (PyAV in-process) against the
encoder it replaced (an ``ffmpeg`` program per clip through imageio-ffmpeg, same preset, CRF
and +faststart), x264 presets medium / ultrafast, and one-frame clips (the fixed cost).

Hopper-v5 (188 steps -> 38 frames at 25 fps) is measured beside HalfCheetah-v5's default, with
variants that locate its extra cost: its floor drawn with a coarser grid (a copy of hopper.xml;
physics unchanged), a lower ``max_fps``, and settings from the grid.

Runs on one core: the process is pinned to one CPU (ffmpeg and llvmpipe's threads inherit
that), torch gets one thread and OMP / BLAS / llvmpipe pools are asked for one (``--no-pin``
leaves the affinity alone). The segment comes from a random rollout with a fixed seed. Needs
the ``test`` extra (imageio writes the PNGs; imageio-ffmpeg is the old encoder), which
``make bench`` installs.
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # thread pools read these when they load: before numpy and Mesa
    from benchmarks.common import single_thread_env

    single_thread_env()
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import dataclasses
import re
import statistics
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import gymnasium as gym
import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np

from benchmarks.common import (
    DOCS,
    ROOT,
    Machine,
    command_line,
    cpu_seconds,
    fmt,
    md_table,
    measure_interleaved,
    one_core,
    update_section,
    versions,
)
from run_settings.sections import RenderConfig
from app.environments import segment_steps_for
from trainer.rl.envs import PhysicsStateInfo, route_mujoco_warnings
from trainer.rl.render import X264_PRESET, SegmentRenderer, encode_mp4

SECTION = "Clip pipeline"
# A subsection of the section that --write-docs carries over from the file as it was:
# observations written by hand (they cite the run they come from).
NOTES_HEADING = "### Notes"
PNG_DIR = ROOT / "docs" / "render-settings"
TARGET_REALTIME = 5.0
CLIP_SECONDS = 1.5
SEED = 0
CHEETAH, HOPPER = "HalfCheetah-v5", "Hopper-v5"

DEFAULT = RenderConfig()
NICE = dataclasses.replace(DEFAULT, shadow_size=1024, msaa_samples=4)  # RenderConfig's "nicer clips"
SHADOWS = (0, 512, 1024, 2048)
MSAA = (0, 4)
SIZES = (256, 384)
# Hopper's floor is drawn as a grid of 0.125 m squares (size="20 20 .125": 320 x 320 quads);
# HalfCheetah's as 40 m squares (size="40 40 40"). The variant draws Hopper's with these.
HOPPER_FLOOR_GRID = 2.0
HOPPER_LOW_FPS = 20.0


def setting_name(cfg: RenderConfig) -> str:
    """File-name-safe name of a setting, e.g. ``256px-shadow1024-msaa4``."""
    size = f"{cfg.width}px" if cfg.width == cfg.height else f"{cfg.width}x{cfg.height}px"
    extra = "-reflections" if cfg.reflections else ""
    if cfg.max_fps != DEFAULT.max_fps:
        extra += f"-fps{cfg.max_fps:g}"
    return f"{size}-shadow{cfg.shadow_size}-msaa{cfg.msaa_samples}{extra}"


def grid(quick: bool) -> list[RenderConfig]:
    """The settings measured; the default comes first (it is the baseline)."""
    if quick:
        configs = [DEFAULT, dataclasses.replace(DEFAULT, shadow_size=1024, msaa_samples=4)]
    else:
        configs = [
            dataclasses.replace(DEFAULT, width=size, height=size, shadow_size=shadow, msaa_samples=msaa)
            for size in SIZES
            for shadow in SHADOWS
            for msaa in MSAA
        ]
    return [DEFAULT] + [c for c in configs if c != DEFAULT]


@dataclass
class Case:
    """One thing to time: an env (as gymnasium ships it, or a variant) at a RenderConfig."""

    env_id: str
    config: RenderConfig
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    tag: str = ""  # file-name part naming the variant, "" for the env as shipped
    note: str = ""  # what the variant changes, for the report

    @property
    def name(self) -> str:
        return (f"{self.tag}-" if self.tag else "") + setting_name(self.config)

    @property
    def png_prefix(self) -> str:
        return "" if self.env_id == CHEETAH else f"{_short(self.env_id).lower()}-"


# --------------------------------------------------------------------------- the segment


def record_states(env_id: str, steps: int, seed: int = SEED, **env_kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
    """States (qpos (T, nq), qvel (T, nv)) of a random rollout, as the trainer records them
    (``PhysicsStateInfo``: the state each action was taken in)."""
    env = PhysicsStateInfo(gym.make(env_id, **env_kwargs))
    try:
        env.reset(seed=seed)
        env.action_space.seed(seed)
        qpos, qvel = [], []
        for _ in range(steps):
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            qpos.append(info["qpos"])
            qvel.append(info["qvel"])
            if terminated or truncated:
                raise RuntimeError(f"{env_id} episode ended after {len(qpos)} of {steps} steps")
        return np.stack(qpos), np.stack(qvel)
    finally:
        env.close()


def coarse_floor_xml(directory: Path, grid_m: float = HOPPER_FLOOR_GRID) -> Path | None:
    """A copy of gymnasium's hopper.xml whose floor is drawn with ``grid_m`` squares.

    A plane's third size is only its rendering grid spacing (MuJoCo collides with the
    infinite plane), so the physics is the same. None if the file has no such floor.
    """
    src = Path(gym.__file__).parent / "envs" / "mujoco" / "assets" / "hopper.xml"
    tree = ET.parse(src)
    floor = tree.getroot().find(".//geom[@name='floor'][@type='plane']")
    if floor is None or len(floor.get("size", "").split()) != 3:
        return None
    half_x, half_y, _ = floor.get("size", "").split()
    floor.set("size", f"{half_x} {half_y} {grid_m:g}")
    out = directory / "hopper-coarse-floor.xml"
    tree.write(out)
    return out


# --------------------------------------------------------------------------- measuring


@dataclass
class SettingResult:
    """Timings of one case, seconds per clip."""

    case: Case
    n_frames: int
    fps: float
    video_bytes: int = 0
    render: list[float] = field(default_factory=list)
    render_cpu: list[float] = field(default_factory=list)
    full: list[float] = field(default_factory=list)
    full_cpu: list[float] = field(default_factory=list)
    png: Path | None = None

    @property
    def config(self) -> RenderConfig:
        return self.case.config

    @property
    def name(self) -> str:
        return self.case.name

    @property
    def clip_seconds(self) -> float:
        return self.n_frames / self.fps

    @property
    def full_ms(self) -> float:
        return 1000 * statistics.median(self.full)

    @property
    def full_min_ms(self) -> float:
        return 1000 * min(self.full)

    @property
    def cpu_ms(self) -> float:
        return 1000 * statistics.median(self.full_cpu)

    @property
    def render_ms(self) -> float:
        return 1000 * statistics.median(self.render)

    @property
    def render_min_ms(self) -> float:
        return 1000 * min(self.render)

    @property
    def render_cpu_ms_per_frame(self) -> float:
        return 1000 * statistics.median(self.render_cpu) / self.n_frames

    @property
    def encode_ms(self) -> float:
        return 1000 * statistics.median(f - r for f, r in zip(self.full, self.render))

    @property
    def encode_cpu_ms(self) -> float:
        return 1000 * statistics.median(f - r for f, r in zip(self.full_cpu, self.render_cpu))

    @property
    def render_fps(self) -> float:
        return self.n_frames / statistics.median(self.render)

    @property
    def realtime(self) -> float:
        """Clip seconds per wall second of the whole pipeline."""
        return self.clip_seconds / statistics.median(self.full)

    @property
    def realtime_cpu(self) -> float:
        """Clip seconds per CPU second: what one idle core would give."""
        return self.clip_seconds / statistics.median(self.full_cpu)


def measure(
    cases: list[Case],
    states: dict[str, tuple[np.ndarray, np.ndarray]],
    *,
    repeats: int,
    png_dir: Path | None,
) -> tuple[list[SettingResult], dict[str, str]]:
    """Time every case, interleaved (one clip of each in turn, ``repeats`` rounds).

    Each case has its own renderer (its own GL context, made once, as the clip process
    does). Per clip: restore + render (``render_frames``), then ``encode_mp4`` of its frames.
    ``states`` maps an env id to its segment (qpos, qvel).
    """
    renderers: list[SegmentRenderer] = []
    info: dict[str, str] = {}
    try:
        for case in cases:
            renderers.append(SegmentRenderer(case.env_id, case.env_kwargs, case.config))
        info["GL renderer"] = _gl_renderer(renderers[0])
        results = []
        for case, renderer in zip(cases, renderers):
            qpos, qvel = states[case.env_id]
            # Warm-up: the first frames of a context compile llvmpipe's shaders. Also checks the
            # benchmark's split pipeline against render_clip.
            clip = renderer.render_clip(qpos, qvel)
            frames = renderer.render_frames(qpos, qvel)
            assert clip.n_frames == frames.shape[0] == renderer.n_frames(qpos.shape[0])
            result = SettingResult(case, clip.n_frames, clip.fps, video_bytes=len(clip.video))
            if png_dir is not None:
                png_dir.mkdir(parents=True, exist_ok=True)
                result.png = png_dir / f"{case.png_prefix}{result.name}.png"
                iio.imwrite(result.png, frames[frames.shape[0] // 2])
            results.append(result)
        for _ in range(repeats):
            for result, renderer in zip(results, renderers):
                qpos, qvel = states[result.case.env_id]
                c0, t0 = cpu_seconds(), time.perf_counter()
                frames = renderer.render_frames(qpos, qvel)
                t1, c1 = time.perf_counter(), cpu_seconds()
                encode_mp4(frames, renderer.fps)
                t2, c2 = time.perf_counter(), cpu_seconds()
                result.render.append(t1 - t0)
                result.render_cpu.append(c1 - c0)
                result.full.append(t2 - t0)
                result.full_cpu.append(c2 - c0)
        return results, info
    finally:
        for renderer in renderers:
            renderer.close()


def _gl_renderer(renderer: SegmentRenderer) -> str:
    """GL_RENDERER of the renderer's context (e.g. llvmpipe), or why it is unknown."""
    try:
        from OpenGL import GL

        renderer._renderer._gl_context.make_current()  # type: ignore[union-attr]
        name = GL.glGetString(GL.GL_RENDERER)
        version = GL.glGetString(GL.GL_VERSION)
        return f"{name.decode()} (GL {version.decode()})" if name else "unknown"
    except Exception as exc:  # noqa: BLE001 - informational only
        return f"unknown ({type(exc).__name__})"


def encode_ffmpeg_program(frames: np.ndarray, fps: float, preset: str = X264_PRESET) -> bytes:
    """The encoder ``encode_mp4`` replaced, as it was: one ``ffmpeg`` program per clip through
    imageio-ffmpeg (libx264, yuv420p, CRF 23, +faststart). The baseline of the encoder table."""
    _, h, w, _ = frames.shape
    with tempfile.TemporaryDirectory(prefix="clip-bench-") as tmp:
        path = os.path.join(tmp, "clip.mp4")
        writer = imageio_ffmpeg.write_frames(
            path, (w, h), pix_fmt_in="rgb24", pix_fmt_out="yuv420p", fps=fps, codec="libx264",
            quality=None, macro_block_size=1,
            output_params=["-preset", preset, "-crf", "23", "-movflags", "+faststart"],
        )
        writer.send(None)  # start ffmpeg
        try:
            for frame in frames:
                writer.send(np.ascontiguousarray(frame))
        finally:
            writer.close()  # waits for ffmpeg, so its CPU time lands in RUSAGE_CHILDREN
        with open(path, "rb") as f:
            return f.read()


@dataclass
class EncoderResult:
    name: str
    ms: float
    min_ms: float
    cpu_ms: float
    size: int


ENC_NOW = f"encode_mp4: PyAV in-process, {X264_PRESET}"
ENC_OLD = f"previous: ffmpeg program via imageio-ffmpeg, {X264_PRESET}"
ENC_NOW_1 = "encode_mp4 of 1 frame (fixed cost)"
ENC_OLD_1 = "previous of 1 frame (fixed cost: program start, +faststart pass)"


def measure_encoders(frames: np.ndarray, fps: float, *, repeats: int) -> dict[str, EncoderResult]:
    """Encoding one clip's frames each way, interleaved."""
    cases = {
        ENC_NOW: lambda: encode_mp4(frames, fps),
        ENC_OLD: lambda: encode_ffmpeg_program(frames, fps),
        "encode_mp4, preset medium (x264's default)": lambda: encode_mp4(frames, fps, preset="medium"),
        "encode_mp4, preset ultrafast": lambda: encode_mp4(frames, fps, preset="ultrafast"),
        ENC_NOW_1: lambda: encode_mp4(frames[:1], fps),
        ENC_OLD_1: lambda: encode_ffmpeg_program(frames[:1], fps),
    }
    sizes = {name: len(fn()) for name, fn in cases.items()}  # also the warm-up
    stats = measure_interleaved(cases, repeats=repeats, warmup=0)
    return {
        name: EncoderResult(name, 1000 * s.median, 1000 * s.min, 1000 * s.cpu_median, sizes[name])
        for name, s in stats.items()
    }


def look_rank(cfg: RenderConfig) -> tuple[int, int, int, int]:
    """Higher is better-looking: anti-aliasing first (thin limbs shimmer without it), then
    shadows at all (they show ground contact), then resolution, then shadow-map size."""
    return (int(cfg.msaa_samples > 0), int(cfg.shadow_size > 0), cfg.width * cfg.height, cfg.shadow_size)


def recommend(results: list[SettingResult]) -> SettingResult | None:
    """The best-looking setting that meets the real-time target on one (idle) core.

    Judged on CPU time: on a shared machine wall time also measures the neighbours.
    """
    ok = [r for r in results if r.realtime_cpu >= TARGET_REALTIME]
    return max(ok, key=lambda r: look_rank(r.config)) if ok else None


# --------------------------------------------------------------------------- output


def _link(r: SettingResult, png_base: Path | None) -> str:
    if r.png is not None and png_base is not None:
        try:
            return f"[{r.name}]({os.path.relpath(r.png, png_base)})"
        except ValueError:
            pass
    return r.name


def _cells(r: SettingResult, base: SettingResult, png_base: Path | None, *, label: str | None = None) -> list[str]:
    image = _link(r, png_base)
    if label:
        image = f"{label}: {image}"
    return [
        image + (" (baseline)" if r is base else ""),
        f"{fmt(r.full_ms)} ({fmt(r.full_min_ms)})",
        fmt(r.cpu_ms),
        f"{fmt(r.render_ms)} ({fmt(r.render_min_ms)})",
        f"{r.render_cpu_ms_per_frame:.1f}",
        fmt(r.encode_ms),
        fmt(r.render_fps),
        f"{r.realtime:.1f}x",
        f"{r.realtime_cpu:.1f}x",
        f"{r.full_ms / base.full_ms:.2f}",
        f"{r.video_bytes / 1024:.0f}",
    ]


HEADERS = [
    "setting",
    "ms/clip median (min)",
    "CPU ms/clip",
    "render-only ms (min)",
    "render CPU ms/frame",
    "encode ms",
    "render frames/s",
    "x real time (wall)",
    "x real time (CPU)",
    "cost vs baseline",
    "KB",
]


def summary_rows(
    default: SettingResult, encoders: dict[str, EncoderResult], hopper: list[SettingResult]
) -> list[list[str]]:
    """Each headline figure beside its baseline from the same run, and their ratio."""
    now, old = encoders[ENC_NOW], encoders[ENC_OLD]
    rows = [
        [f"clip, default RenderConfig ({CHEETAH}, {default.n_frames} frames), ms",
         fmt(default.full_ms), "render-only floor (no encode)", fmt(default.render_ms),
         f"{default.full_ms / default.render_ms:.2f}"],
        ["clip x real time, CPU time", f"{default.realtime_cpu:.1f}x", "target",
         f"{TARGET_REALTIME:g}x", f"{default.realtime_cpu / TARGET_REALTIME:.2f}"],
        ["clip x real time, wall time", f"{default.realtime:.1f}x", "target",
         f"{TARGET_REALTIME:g}x", f"{default.realtime / TARGET_REALTIME:.2f}"],
        [f"encode_mp4 of the clip's frames (PyAV, {X264_PRESET}), ms", fmt(now.ms),
         "previous encoder (ffmpeg program per clip)", fmt(old.ms), f"{now.ms / old.ms:.2f}"],
        ["encode_mp4 of the clip's frames, CPU ms", fmt(now.cpu_ms),
         "previous encoder, CPU ms", fmt(old.cpu_ms), f"{now.cpu_ms / old.cpu_ms:.2f}" if old.cpu_ms > 0 else "n/a"],
    ]
    by_tag = {(r.case.env_id, r.case.tag, r.config): r for r in hopper}
    hop = by_tag.get((HOPPER, "", DEFAULT))
    ref = by_tag.get((CHEETAH, "", DEFAULT))
    coarse = next((r for r in hopper if r.case.env_id == HOPPER and r.case.tag and r.config == DEFAULT), None)
    if hop is not None and ref is not None:
        rows.append([f"{HOPPER} render CPU ms per frame, default", f"{hop.render_cpu_ms_per_frame:.1f}",
                     f"{CHEETAH}, same run", f"{ref.render_cpu_ms_per_frame:.1f}",
                     f"{hop.render_cpu_ms_per_frame / ref.render_cpu_ms_per_frame:.2f}"])
    if hop is not None:
        rows.append([f"{HOPPER} clip ({hop.n_frames} frames), ms", fmt(hop.full_ms), "real time",
                     fmt(1000 * hop.clip_seconds), f"{hop.realtime:.1f}x wall, {hop.realtime_cpu:.1f}x CPU"])
    if hop is not None and coarse is not None:
        rows.append([f"{HOPPER} clip, floor drawn with {HOPPER_FLOOR_GRID:g} m squares, ms", fmt(coarse.full_ms),
                     f"{HOPPER} clip as shipped", fmt(hop.full_ms), f"{coarse.full_ms / hop.full_ms:.2f}"])
    return rows


def report(
    cheetah: list[SettingResult],
    hopper: list[SettingResult],
    pick: SettingResult | None,
    encoders: dict[str, EncoderResult],
    *,
    machine: Machine,
    command: str,
    repeats: int,
    enc_repeats: int,
    quick: bool,
    png_base: Path | None,
) -> str:
    default = cheetah[0]
    budget = 1000 * CLIP_SECONDS / TARGET_REALTIME
    lines = [
        f"Command: `{command}`" + (" (quick mode: a smoke test, not figures to cite)" if quick else ""),
        "",
        f"Run {machine.started:%Y-%m-%d %H:%M %Z}.",
        "",
        *machine.lines(),
        "",
        (f"A clip: {CHEETAH}, {default.n_frames} frames at {default.fps:g} fps "
        f"({default.clip_seconds:g} s), states of a random rollout (seed {SEED}); per clip: restore "
        "each state + render (`SegmentRenderer.render_frames`), then `encode_mp4` (H.264, yuv420p, "
        f"x264 preset {X264_PRESET}, CRF 23, +faststart; PyAV in-process): the two halves of "
        "`render_clip`. Each renderer (GL context) is made once and warmed up; cases are "
        f"interleaved, {_rounds(repeats)}; median (min). CPU time is this process's and its children's."),
        "",
        "### Summary",
        "",
        md_table(["figure", "value", "baseline (same run)", "baseline value", "ratio"],
                 summary_rows(default, encoders, hopper)),
        "",
        "### Default RenderConfig",
        "",
        f"`{_config_repr(DEFAULT)}`",
        "",
        (f"- Full pipeline: **{fmt(default.full_ms)} ms per clip** (min {fmt(default.full_min_ms)}; "
        f"CPU {fmt(default.cpu_ms)} ms) = **{default.realtime:.1f}x real time** on wall time, "
        f"**{default.realtime_cpu:.1f}x on CPU time** (target >= {TARGET_REALTIME:g}x, a {fmt(budget)} ms "
        f"budget: {'met' if default.realtime_cpu >= TARGET_REALTIME else 'not met'} on CPU time, "
        f"{'met' if default.realtime >= TARGET_REALTIME else 'not met'} on wall time)."),
        (f"- Baseline, render-only floor (no encode): {fmt(default.render_ms)} ms "
        f"({default.render_fps:.0f} frames/s; CPU {default.render_cpu_ms_per_frame:.1f} ms a frame); "
        f"encoding adds {fmt(default.encode_ms)} ms ({100 * default.encode_ms / default.full_ms:.0f}% "
        f"of the clip; CPU {fmt(default.encode_cpu_ms)} ms). Pipeline / floor = "
        f"{default.full_ms / default.render_ms:.2f}."),
        "",
        f"### Settings grid ({CHEETAH})",
        "",
        ("\"cost vs baseline\" is ms/clip over the default's ms/clip in the same run; "
        "\"x real time\" is clip seconds per second of the whole pipeline (wall, and CPU: what an "
        "idle core would give). One frame of each setting (the middle one) is linked."),
        "",
        md_table(HEADERS, [_cells(r, default, png_base) for r in cheetah]),
        "",
        "### Recommended default",
        "",
    ]
    if pick is None:
        fastest = max(cheetah, key=lambda r: r.realtime_cpu)
        lines.append(
            f"- **No setting reached {TARGET_REALTIME:g}x real time** on CPU time; the fastest, "
            f"{fastest.name}, made {fastest.realtime_cpu:.1f}x."
        )
    else:
        same = " (the current default)" if pick.config == DEFAULT else " (not the current default)"
        lines.append(
            f"- **`{_config_repr(pick.config)}`** ({pick.name}){same}, the best-looking setting at "
            f">= {TARGET_REALTIME:g}x: {pick.realtime_cpu:.1f}x on CPU time ({pick.realtime:.1f}x wall "
            f"under this load); {pick.full_ms / default.full_ms:.2f}x the default's cost."
        )
    lines += [
        "",
        ("Judged on CPU time (on a loaded machine wall time measures the neighbours too). Look is "
        "ranked: anti-aliasing on first (thin limbs shimmer in motion without it), then shadows "
        "on (they show ground contact), then resolution, then shadow-map size."),
    ]
    enc = list(encoders.values())
    old = encoders[ENC_OLD]
    lines += [
        "",
        "### Encoding",
        "",
        (f"The default's {default.n_frames} frames ({default.config.width}x{default.config.height}), "
        f"each way in turn, {_rounds(enc_repeats)}. Baseline: the encoder `encode_mp4` replaced, an "
        "`ffmpeg` program started per clip through imageio-ffmpeg (same preset, CRF 23, +faststart; "
        "x264's own thread count, on the one pinned core). The one-frame clips are the fixed cost "
        "every clip pays."),
        "",
        md_table(
            ["encoder", "ms median (min)", "CPU ms", "vs previous encoder", "KB"],
            [[e.name + (" (baseline)" if e is old else ""), f"{fmt(e.ms)} ({fmt(e.min_ms)})", fmt(e.cpu_ms),
              f"{e.ms / old.ms:.2f}", f"{e.size / 1024:.1f}"] for e in enc],
        ),
        "",
        (f"Of the {fmt(budget)} ms a clip may take for {TARGET_REALTIME:g}x real time, encode_mp4 takes "
        f"{100 * encoders[ENC_NOW].ms / budget:.0f}% (the previous encoder {100 * old.ms / budget:.0f}%)."),
    ]
    hop_base = next((r for r in hopper if r.case.env_id == HOPPER and not r.case.tag and r.config == DEFAULT), hopper[0])
    notes = [f"- {_short(r.case.env_id)} `{r.name}`: {r.case.note}" for r in hopper if r.case.note]
    lines += [
        "",
        f"### {HOPPER}",
        "",
        (f"{hop_base.n_frames} frames at {hop_base.fps:g} fps ({hop_base.clip_seconds:g} s: 188 "
        "steps of dt 0.008 s, every 5th rendered), random rollout with "
        f"`terminate_when_unhealthy=False` (random actions fall within ~50 steps), interleaved with "
        f"{CHEETAH}'s default clip as a reference. Baseline: {HOPPER}'s default."),
        "",
        *notes,
        "",
        md_table(HEADERS, [_cells(r, hop_base, png_base, label=_short(r.case.env_id)) for r in hopper]),
    ]
    return "\n".join(lines)


def _short(env_id: str) -> str:
    return env_id.split("-")[0]


def _rounds(n: int) -> str:
    return f"{n} round" + ("s" if n != 1 else "")


def _config_repr(cfg: RenderConfig) -> str:
    fields = ", ".join(
        f"{f.name}={getattr(cfg, f.name)!r}"
        for f in dataclasses.fields(cfg)
        if f.name != "max_fps" or cfg.max_fps != DEFAULT.max_fps
    )
    return f"RenderConfig({fields})"


def kept_notes(path: Path) -> str:
    """The hand-written ``### Notes`` subsection of the section in ``path``, or ""."""
    if not path.exists():
        return ""
    match = re.search(rf"^## {re.escape(SECTION)}\n(.*?)(?=^## |\Z)", path.read_text(), re.MULTILINE | re.DOTALL)
    if not match:
        return ""
    notes = re.search(rf"^{re.escape(NOTES_HEADING)}\n.*", match.group(1), re.MULTILINE | re.DOTALL)
    return notes.group(0).strip("\n") if notes else ""


# --------------------------------------------------------------------------- entry point


def hopper_cases(quick: bool, extra: list[RenderConfig], coarse_xml: Path | None) -> list[Case]:
    """Hopper's default first (the baseline), HalfCheetah's default as a reference, then variants."""
    cases = [Case(HOPPER, DEFAULT), Case(CHEETAH, DEFAULT, note="reference, the same clip as the grid's default")]
    if coarse_xml is not None:
        cases.append(Case(
            HOPPER, DEFAULT, {"xml_file": str(coarse_xml)}, tag=f"floor{HOPPER_FLOOR_GRID:g}m",
            note=(f"hopper.xml's floor drawn with {HOPPER_FLOOR_GRID:g} m grid squares instead of 0.125 m "
                  "(a copy of the file, passed as `xml_file`; a plane's third size is only its rendering "
                  "grid, so the physics is unchanged)"),
        ))
    if quick:
        return cases
    cases.append(Case(HOPPER, dataclasses.replace(DEFAULT, max_fps=HOPPER_LOW_FPS),
                      note=f"max_fps={HOPPER_LOW_FPS:g}: fewer frames a clip"))
    for cfg in [NICE, *extra]:
        if cfg != DEFAULT and all(c.config != cfg or c.env_id != HOPPER for c in cases):
            cases.append(Case(HOPPER, cfg))
    if coarse_xml is not None:
        cases.append(Case(HOPPER, NICE, {"xml_file": str(coarse_xml)}, tag=f"floor{HOPPER_FLOOR_GRID:g}m"))
    return cases


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.clips", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="smoke test: 2 settings, 1 round")
    parser.add_argument("--repeats", type=int, default=None, help="rounds over all settings (default 5, quick 1)")
    parser.add_argument("--write-docs", action="store_true", help=f"write the '## {SECTION}' section of --docs")
    parser.add_argument("--docs", type=Path, default=DOCS, help="markdown file to update (default docs/benchmarks.md)")
    parser.add_argument("--png-dir", type=Path, default=PNG_DIR, help="where one frame per setting goes")
    parser.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    args = parser.parse_args(argv)
    repeats = args.repeats or (1 if args.quick else 5)
    enc_repeats = repeats if args.quick else max(7, repeats)

    route_mujoco_warnings()
    machine = Machine.now()
    with one_core(pin=not args.no_pin) as core, tempfile.TemporaryDirectory(prefix="clips-bench-") as tmp:
        states = {
            CHEETAH: record_states(CHEETAH, segment_steps_for(CLIP_SECONDS, 0.05)),
            HOPPER: record_states(HOPPER, segment_steps_for(CLIP_SECONDS, 0.008), terminate_when_unhealthy=False),
        }
        configs = grid(args.quick)
        print(f"clips: {CHEETAH}, {len(configs)} settings x {repeats} rounds; {core.describe()}", flush=True)
        cheetah, info = measure([Case(CHEETAH, c) for c in configs], states, repeats=repeats, png_dir=args.png_dir)
        pick = recommend(cheetah)
        cheapest = max(cheetah, key=lambda r: r.realtime_cpu).config

        with SegmentRenderer(CHEETAH, {}, DEFAULT) as renderer:
            default_frames, default_fps = renderer.render_frames(*states[CHEETAH]), renderer.fps
        print(f"clips: encoders, {enc_repeats} rounds", flush=True)
        encoders = measure_encoders(default_frames, default_fps, repeats=enc_repeats)

        extra = [pick.config] if pick is not None else []
        cases = hopper_cases(args.quick, extra + [cheapest], coarse_floor_xml(Path(tmp)))
        print(f"clips: {HOPPER}, {len(cases)} cases x {repeats} rounds", flush=True)
        hopper, _ = measure(cases, states, repeats=repeats, png_dir=args.png_dir)
    machine.finish()
    machine.extra["One core"] = core.describe()
    machine.extra["GL"] = info.get("GL renderer", "unknown")
    machine.extra["Versions"] = (
        versions("mujoco", "gymnasium", "numpy", "av")
        + f" (FFmpeg {getattr(av, 'ffmpeg_version_info', '?')}); previous encoder: imageio-ffmpeg "
        + f"{getattr(imageio_ffmpeg, '__version__', '?')}, ffmpeg {imageio_ffmpeg.get_ffmpeg_version()}"
    )
    text = report(
        cheetah,
        hopper,
        pick,
        encoders,
        machine=machine,
        command=command_line("benchmarks.clips", argv),
        repeats=repeats,
        enc_repeats=enc_repeats,
        quick=args.quick,
        png_base=args.docs.parent,
    )
    print()
    print(text)
    if args.write_docs:
        notes = kept_notes(args.docs)
        update_section(args.docs, SECTION, text + ("\n\n" + notes if notes else ""))
        print(f"\nwrote '## {SECTION}' to {args.docs}" + (" (kept its hand-written notes)" if notes else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
