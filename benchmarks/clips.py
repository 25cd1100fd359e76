"""Clip pipeline: milliseconds to turn a stored segment into an MP4 clip, on one core.

    .venv/bin/python -m benchmarks.clips [--quick] [--repeats 5] [--write-docs]

One clip is what the trainer's clip process makes per query: a 1.5 s HalfCheetah-v5 segment
(30 env steps, 30 frames at 20 fps) restored state by state into MuJoCo, rendered off-screen
(EGL; Mesa llvmpipe without a GPU) and encoded as H.264 MP4 (``SegmentRenderer.render_frames``
then ``encode_mp4``, which is what ``render_clip`` does). Baselines in the same run: the
render-only floor (restore + render, no encode), real time (clip seconds per wall second;
target >= 5x on one core) and the default ``RenderConfig``. A grid of settings (shadow map
0/512/1024/2048, MSAA 0/4, 256/384 px) is measured interleaved with the default, and one frame
of each is written to ``docs/render-settings/<name>.png``. Hopper-v5 (188 steps -> 38 frames
at 25 fps) is measured at the default and at the recommended setting.

Runs on one core: the process is pinned to one CPU (ffmpeg and llvmpipe's threads inherit
that), torch gets one thread and OMP / BLAS / llvmpipe pools are asked for one (``--no-pin``
leaves the affinity alone). The segment comes from a random rollout with a fixed seed.
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # thread pools read these when they load: before numpy and Mesa
    from benchmarks.common import single_thread_env

    single_thread_env()
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import dataclasses
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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
from trainer.envs import PhysicsStateInfo, route_mujoco_warnings, segment_steps_for
from trainer.render import RenderConfig, SegmentRenderer, encode_mp4

SECTION = "Clip pipeline"
PNG_DIR = ROOT / "docs" / "render-settings"
TARGET_REALTIME = 5.0
CLIP_SECONDS = 1.5
SEED = 0

DEFAULT = RenderConfig()
SHADOWS = (0, 512, 1024, 2048)
MSAA = (0, 4)
SIZES = (256, 384)


def setting_name(cfg: RenderConfig) -> str:
    """File-name-safe name of a setting, e.g. ``256px-shadow1024-msaa4``."""
    size = f"{cfg.width}px" if cfg.width == cfg.height else f"{cfg.width}x{cfg.height}px"
    extra = "-reflections" if cfg.reflections else ""
    return f"{size}-shadow{cfg.shadow_size}-msaa{cfg.msaa_samples}{extra}"


def grid(quick: bool) -> list[RenderConfig]:
    """The settings measured; the default comes first (it is the baseline)."""
    if quick:
        configs = [DEFAULT, dataclasses.replace(DEFAULT, shadow_size=0, msaa_samples=0)]
    else:
        configs = [
            dataclasses.replace(DEFAULT, width=size, height=size, shadow_size=shadow, msaa_samples=msaa)
            for size in SIZES
            for shadow in SHADOWS
            for msaa in MSAA
        ]
    configs = [DEFAULT] + [c for c in configs if c != DEFAULT]
    return configs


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


# --------------------------------------------------------------------------- measuring


@dataclass
class SettingResult:
    """Timings of one setting, seconds per clip."""

    config: RenderConfig
    n_frames: int
    fps: float
    video_bytes: int = 0
    render: list[float] = field(default_factory=list)
    full: list[float] = field(default_factory=list)
    full_cpu: list[float] = field(default_factory=list)
    fast_cpu: list[float] = field(default_factory=list)
    fast: list[float] = field(default_factory=list)
    png: Path | None = None

    @property
    def name(self) -> str:
        return setting_name(self.config)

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
    def encode_ms(self) -> float:
        return 1000 * statistics.median(f - r for f, r in zip(self.full, self.render))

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

    @property
    def realtime_fast_cpu(self) -> float:
        """As ``realtime_cpu`` with the x264 ``-preset veryfast`` encode instead of encode_mp4's."""
        return self.clip_seconds / statistics.median(self.fast_cpu)


def measure(
    env_id: str,
    configs: list[RenderConfig],
    qpos: np.ndarray,
    qvel: np.ndarray,
    *,
    repeats: int,
    png_dir: Path | None,
    png_prefix: str = "",
) -> tuple[list[SettingResult], dict[str, str]]:
    """Time every setting, interleaved (one clip of each in turn, ``repeats`` rounds).

    Each setting has its own renderer (its own GL context, made once, as the clip process
    does). Per clip: restore + render (``render_frames``) then ``encode_mp4``; then, as a
    proposal, the same frames encoded with x264 ``-preset veryfast``.
    """
    renderers = [SegmentRenderer(env_id, {}, cfg) for cfg in configs]
    info: dict[str, str] = {}
    try:
        info["GL renderer"] = _gl_renderer(renderers[0])
        results = []
        for cfg, renderer in zip(configs, renderers):
            # Warm-up: the first frames of a context compile llvmpipe's shaders. Also checks the
            # benchmark's split pipeline against render_clip.
            clip = renderer.render_clip(qpos, qvel)
            frames = renderer.render_frames(qpos, qvel)
            assert clip.n_frames == frames.shape[0] == renderer.n_frames(qpos.shape[0])
            result = SettingResult(cfg, clip.n_frames, clip.fps, video_bytes=len(clip.video))
            if png_dir is not None:
                png_dir.mkdir(parents=True, exist_ok=True)
                result.png = png_dir / f"{png_prefix}{result.name}.png"
                iio.imwrite(result.png, frames[frames.shape[0] // 2])
            results.append(result)
        for _ in range(repeats):
            for result, renderer in zip(results, renderers):
                c0, t0 = cpu_seconds(), time.perf_counter()
                frames = renderer.render_frames(qpos, qvel)
                t1, c1 = time.perf_counter(), cpu_seconds()
                encode_mp4(frames, renderer.fps)
                t2, c2 = time.perf_counter(), cpu_seconds()
                encode_variant(frames, renderer.fps, "veryfast")
                t3, c3 = time.perf_counter(), cpu_seconds()
                result.render.append(t1 - t0)
                result.full.append(t2 - t0)
                result.full_cpu.append(c2 - c0)
                result.fast.append((t1 - t0) + (t3 - t2))
                result.fast_cpu.append((c1 - c0) + (c3 - c2))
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


def encode_variant(frames: np.ndarray, fps: float, preset: str | None) -> int:
    """``encode_mp4``'s encode with an x264 ``-preset`` (None: x264's default, medium); returns
    the size in bytes. A proposal to measure, not what the trainer runs."""
    _, h, w, _ = frames.shape
    with tempfile.TemporaryDirectory(prefix="clip-bench-") as tmp:
        path = os.path.join(tmp, "clip.mp4")
        params = ["-crf", "23"] + (["-preset", preset] if preset else []) + ["-movflags", "+faststart"]
        writer = imageio_ffmpeg.write_frames(
            path, (w, h), pix_fmt_in="rgb24", pix_fmt_out="yuv420p", fps=fps, codec="libx264",
            quality=None, macro_block_size=1, output_params=params,
        )
        writer.send(None)
        try:
            for frame in frames:
                writer.send(np.ascontiguousarray(frame))
        finally:
            writer.close()
        return os.path.getsize(path)


def measure_encoders(frames: np.ndarray, fps: float, *, repeats: int) -> list[tuple[str, float, float, int]]:
    """(variant, median ms, min ms, bytes) of encoding one clip's frames, interleaved."""
    cases = {
        "encode_mp4 as is (x264 preset medium)": lambda: len(encode_mp4(frames, fps)),
        "-preset veryfast": lambda: encode_variant(frames, fps, "veryfast"),
        "-preset ultrafast": lambda: encode_variant(frames, fps, "ultrafast"),
        "encode_mp4 of 1 frame (fixed cost: ffmpeg start, +faststart pass)": lambda: len(encode_mp4(frames[:1], fps)),
    }
    sizes = {name: int(fn()) for name, fn in cases.items()}
    stats = measure_interleaved(cases, repeats=repeats, warmup=0)
    return [(name, 1000 * s.median, 1000 * s.min, sizes[name]) for name, s in stats.items()]


def look_rank(cfg: RenderConfig) -> tuple[int, int, int, int]:
    """Higher is better-looking: anti-aliasing first (thin limbs shimmer without it), then
    shadows at all (they show ground contact), then resolution, then shadow-map size."""
    return (int(cfg.msaa_samples > 0), int(cfg.shadow_size > 0), cfg.width * cfg.height, cfg.shadow_size)


def recommend(results: list[SettingResult], *, fast_encoder: bool = False) -> SettingResult | None:
    """The best-looking setting that meets the real-time target on one (idle) core, with
    encode_mp4 as it is or (``fast_encoder``) with x264 ``-preset veryfast``.

    Judged on CPU time: on a shared machine wall time also measures the neighbours.
    """
    ok = [r for r in results if (r.realtime_fast_cpu if fast_encoder else r.realtime_cpu) >= TARGET_REALTIME]
    return max(ok, key=lambda r: look_rank(r.config)) if ok else None


# --------------------------------------------------------------------------- output


def _cells(r: SettingResult, default: SettingResult, png_base: Path | None) -> list[str]:
    image = r.name
    if r.png is not None and png_base is not None:
        try:
            image = f"[{r.name}]({os.path.relpath(r.png, png_base)})"
        except ValueError:
            image = r.name
    return [
        image + (" (default)" if r.config == DEFAULT else ""),
        f"{fmt(r.full_ms)} ({fmt(r.full_min_ms)})",
        fmt(r.cpu_ms),
        f"{fmt(r.render_ms)} ({fmt(r.render_min_ms)})",
        fmt(r.encode_ms),
        fmt(r.render_fps),
        f"{r.realtime:.1f}x",
        f"{r.realtime_cpu:.1f}x",
        f"{r.realtime_fast_cpu:.1f}x",
        f"{r.full_ms / default.full_ms:.2f}",
        f"{r.video_bytes / 1024:.0f}",
    ]


HEADERS = [
    "setting",
    "ms/clip median (min)",
    "CPU ms/clip",
    "render-only ms (min)",
    "encode ms",
    "render frames/s",
    "x real time (wall)",
    "x real time (CPU)",
    "x real time (CPU, veryfast encode)",
    "cost vs default",
    "KB",
]


def report(
    cheetah: list[SettingResult],
    hopper: list[SettingResult],
    pick: SettingResult | None,
    pick_fast: SettingResult | None,
    encoders: list[tuple[str, float, float, int]],
    *,
    machine: Machine,
    command: str,
    repeats: int,
    quick: bool,
    png_base: Path | None,
) -> str:
    default = cheetah[0]
    lines = [
        f"Command: `{command}`" + (" (quick mode: a smoke test, not figures to cite)" if quick else ""),
        "",
        f"Run {machine.started:%Y-%m-%d %H:%M %Z}.",
        "",
        *machine.lines(),
        "",
        (f"A clip: HalfCheetah-v5, {default.n_frames} frames at {default.fps:g} fps "
        f"({default.clip_seconds:g} s), states of a random rollout (seed {SEED}); per clip: restore "
        "each state + render (`SegmentRenderer.render_frames`), then `encode_mp4` (H.264, yuv420p, "
        "+faststart): the two halves of `render_clip`. Each renderer (GL context) is made once "
        f"and warmed up; settings are interleaved, {repeats} rounds; median (min)."),
        "",
        "### Default RenderConfig",
        "",
        f"`{_config_repr(DEFAULT)}`",
        "",
        (f"- Full pipeline: **{fmt(default.full_ms)} ms per clip** (min {fmt(default.full_min_ms)}; "
        f"CPU {fmt(default.cpu_ms)} ms) = **{default.realtime:.1f}x real time** on wall time, "
        f"{default.realtime_cpu:.1f}x on CPU time (target >= {TARGET_REALTIME:g}x: "
        f"{'met' if default.realtime_cpu >= TARGET_REALTIME else 'not met'})."),
        (f"- Baseline, render-only floor (no encode): {fmt(default.render_ms)} ms "
        f"({default.render_fps:.0f} frames/s); encoding adds {fmt(default.encode_ms)} ms "
        f"({100 * default.encode_ms / default.full_ms:.0f}% of the clip). "
        f"Pipeline / floor = {default.full_ms / default.render_ms:.2f}."),
        "",
        "### Settings grid (HalfCheetah-v5)",
        "",
        ("\"cost vs default\" is ms/clip over the default's ms/clip in the same run; "
        "\"x real time\" is clip seconds per second of the whole pipeline (wall, and CPU: what an "
        "idle core would give). One frame of each setting (the middle one) is linked."),
        "",
        md_table(HEADERS, [_cells(r, default, png_base) for r in cheetah]),
        "",
        "### Recommended default",
        "",
    ]
    fastest = max(cheetah, key=lambda r: r.realtime_cpu)
    for label, chosen, fast in (("encode_mp4 as it is", pick, False), ("x264 `-preset veryfast` (proposal)", pick_fast, True)):
        if chosen is None:
            lines.append(
                f"- With {label}: **no setting reached {TARGET_REALTIME:g}x real time** on CPU time; the "
                f"fastest, {fastest.name}, made {fastest.realtime_fast_cpu if fast else fastest.realtime_cpu:.1f}x."
            )
        else:
            ratio = chosen.realtime_fast_cpu if fast else chosen.realtime_cpu
            lines.append(
                f"- With {label}: **`{_config_repr(chosen.config)}`** ({chosen.name}), the best-looking "
                f"setting at >= {TARGET_REALTIME:g}x: {ratio:.1f}x on CPU time ({chosen.realtime:.1f}x wall "
                f"with encode_mp4 under this load); {chosen.full_ms / default.full_ms:.2f}x the default's cost."
            )
    lines += [
        "",
        ("Judged on CPU time (on a loaded machine wall time measures the neighbours too). Look is "
        "ranked: anti-aliasing on first (thin limbs shimmer in motion without it), then shadows "
        "on (they show ground contact), then resolution, then shadow-map size. In the frames, a "
        "512 shadow map is coarse enough to ghost the thin legs; 1024 and 2048 look alike at 256 px."),
    ]
    fixed = encoders[-1][1]
    lines += [
        "",
        "### Encoding",
        "",
        (f"`encode_mp4` of the default's {default.n_frames} frames beside x264 presets (same CRF 23, "
        "same +faststart; interleaved). The fixed cost (one-frame clip) is what any clip pays."),
        "",
        md_table(
            ["encoder", "ms median (min)", "vs encode_mp4", "KB"],
            [[name, f"{fmt(ms)} ({fmt(mn)})", f"{ms / encoders[0][1]:.2f}", f"{size / 1024:.0f}"] for name, ms, mn, size in encoders],
        ),
        "",
        (f"With the fixed {fmt(fixed)} ms and the pipeline's {fmt(1000 * CLIP_SECONDS / TARGET_REALTIME)} ms budget "
        f"for {TARGET_REALTIME:g}x real time, encoding alone takes "
        f"{100 * encoders[0][1] / (1000 * CLIP_SECONDS / TARGET_REALTIME):.0f}% of the budget."),
        "",
        "### Hopper-v5",
        "",
        (f"{hopper[0].n_frames} frames at {hopper[0].fps:g} fps ({hopper[0].clip_seconds:g} s: 188 "
        "steps of dt 0.008 s, every 5th rendered), random rollout with "
        "`terminate_when_unhealthy=False` (random actions fall within ~50 steps)."),
        "",
        md_table(HEADERS, [_cells(r, hopper[0], png_base) for r in hopper]),
    ]
    return "\n".join(lines)


def _config_repr(cfg: RenderConfig) -> str:
    fields = ", ".join(
        f"{f.name}={getattr(cfg, f.name)!r}" for f in dataclasses.fields(cfg) if f.name != "max_fps"
    )
    return f"RenderConfig({fields})"


# --------------------------------------------------------------------------- entry point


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

    route_mujoco_warnings()
    machine = Machine.now()
    with one_core(pin=not args.no_pin) as core:
        cheetah_steps = segment_steps_for(CLIP_SECONDS, 0.05)
        qpos, qvel = record_states("HalfCheetah-v5", cheetah_steps)
        print(f"clips: HalfCheetah-v5, {len(grid(args.quick))} settings x {repeats} rounds; {core.describe()}", flush=True)
        cheetah, info = measure("HalfCheetah-v5", grid(args.quick), qpos, qvel, repeats=repeats, png_dir=args.png_dir)
        pick = recommend(cheetah)
        pick_fast = recommend(cheetah, fast_encoder=True)
        cheapest = max(cheetah, key=lambda r: r.realtime_cpu).config
        with SegmentRenderer("HalfCheetah-v5", {}, DEFAULT) as renderer:
            default_frames, default_fps = renderer.render_frames(qpos, qvel), renderer.fps
        encoders = measure_encoders(default_frames, default_fps, repeats=max(3, repeats))
        hopper_configs = [DEFAULT]
        for extra in (pick, pick_fast):
            if extra is not None and extra.config not in hopper_configs:
                hopper_configs.append(extra.config)
        if cheapest not in hopper_configs:
            hopper_configs.append(cheapest)
        hopper_steps = segment_steps_for(CLIP_SECONDS, 0.008)
        hq, hv = record_states("Hopper-v5", hopper_steps, terminate_when_unhealthy=False)
        print(f"clips: Hopper-v5, {len(hopper_configs)} settings x {repeats} rounds", flush=True)
        hopper, _ = measure(
            "Hopper-v5", hopper_configs, hq, hv, repeats=repeats, png_dir=args.png_dir, png_prefix="hopper-"
        )
    machine.finish()
    machine.extra["One core"] = core.describe()
    machine.extra["GL"] = info.get("GL renderer", "unknown")
    machine.extra["Versions"] = versions("mujoco", "gymnasium", "numpy", "imageio") + ", ffmpeg via imageio-ffmpeg"
    text = report(
        cheetah,
        hopper,
        pick,
        pick_fast,
        encoders,
        machine=machine,
        command=command_line("benchmarks.clips", argv),
        repeats=repeats,
        quick=args.quick,
        png_base=args.docs.parent,
    )
    print()
    print(text)
    if args.write_docs:
        update_section(args.docs, SECTION, text)
        print(f"\nwrote '## {SECTION}' to {args.docs}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
