"""Shared helpers of the benchmarks: one-core set-up, timing, the machine, markdown output.

Machines here are shared and noisy, so every figure is reported beside a baseline measured
in the same run, interleaved with it (A, B, A, B, ...), so that a change of load hits both.
Each timing is repeated; the median is the figure and the minimum is shown beside it. CPU
time (this process and the children it waited for, e.g. ffmpeg) is recorded too: on a loaded
machine wall time measures the neighbours as well, CPU time much less so.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import platform
import re
import resource
import shlex
import statistics
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs" / "benchmarks.md"
# The clips of a --quick run, which checks the wiring: llvmpipe drawing full-size ones was most
# of its CPU.
QUICK_RENDER = {"width": 64, "height": 48}

# Thread pools that read their size from the environment when the library loads. Set by the
# benchmarks' entry points before numpy / torch / Mesa are imported (see ``single_thread_env``).
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "LP_NUM_THREADS")


def single_thread_env() -> None:
    """Ask every thread pool for one thread, unless the user chose otherwise.

    Must run before numpy, torch and the GL driver load (call it at the top of a ``__main__``
    module); later calls only affect child processes. ``LP_NUM_THREADS`` is Mesa llvmpipe's
    rasteriser threads (by default one per core).
    """
    for name in THREAD_ENV:
        os.environ.setdefault(name, "1")
    os.environ.setdefault("MUJOCO_GL", "egl")


# --------------------------------------------------------------------------- one core


@dataclass
class CoreSetup:
    """What ``one_core`` set, for the report."""

    pinned_cpu: int | None
    torch_threads: int | None
    thread_env: dict[str, str]

    def describe(self) -> str:
        pin = f"pinned to CPU {self.pinned_cpu} (sched_setaffinity; children inherit it)" if self.pinned_cpu is not None else "not pinned"
        env = ", ".join(f"{k}={v}" for k, v in self.thread_env.items()) or "none set"
        torch_part = f"torch threads {self.torch_threads}" if self.torch_threads is not None else "torch not loaded"
        return f"{pin}; {torch_part}; thread env: {env}"


@contextlib.contextmanager
def one_core(pin: bool = True, torch_threads: int | None = 1) -> Iterator[CoreSetup]:
    """Run the block on one CPU (affinity, inherited by ffmpeg and llvmpipe threads) with one
    torch thread; both are restored on exit, so tests can call a benchmark in-process."""
    old_affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    pinned = None
    if pin and old_affinity:
        pinned = min(old_affinity)
        os.sched_setaffinity(0, {pinned})
    old_threads = None
    torch_mod = sys.modules.get("torch")
    if torch_threads is not None:
        import torch

        torch_mod = torch
        old_threads = torch.get_num_threads()
        torch.set_num_threads(torch_threads)
    setup = CoreSetup(
        pinned_cpu=pinned,
        torch_threads=torch_mod.get_num_threads() if torch_mod is not None else None,
        thread_env={k: os.environ[k] for k in THREAD_ENV if k in os.environ},
    )
    try:
        yield setup
    finally:
        if old_threads is not None and torch_mod is not None:
            torch_mod.set_num_threads(old_threads)
        if pinned is not None and old_affinity:
            os.sched_setaffinity(0, old_affinity)


# --------------------------------------------------------------------------- timing


def cpu_seconds() -> float:
    """User + system CPU of this process (all threads) and of its waited-for children."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


@dataclass
class Stats:
    """Repeated measurements of one thing, in seconds per call."""

    wall: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)

    @property
    def median(self) -> float:
        return statistics.median(self.wall)

    @property
    def min(self) -> float:
        return min(self.wall)

    @property
    def cpu_median(self) -> float:
        return statistics.median(self.cpu)

    @property
    def n(self) -> int:
        return len(self.wall)


def measure_interleaved(
    cases: Mapping[str, Callable[[], object]],
    *,
    repeats: int,
    number: int = 1,
    warmup: int = 1,
) -> dict[str, Stats]:
    """Time each case ``repeats`` times, round-robin (a, b, c, a, b, c, ...).

    Each sample is ``number`` calls; the figure per call is the sample / ``number``. Every
    case is called ``warmup`` times first (caches, lazy initialisation, first-call costs).
    """
    if repeats < 1 or number < 1:
        raise ValueError("repeats and number must be >= 1")
    for fn in cases.values():
        for _ in range(warmup):
            fn()
    out = {name: Stats() for name in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            c0, t0 = cpu_seconds(), time.perf_counter()
            for _ in range(number):
                fn()
            t1, c1 = time.perf_counter(), cpu_seconds()
            out[name].wall.append((t1 - t0) / number)
            out[name].cpu.append((c1 - c0) / number)
    return out


def timed(fn: Callable[[], object]) -> tuple[object, float, float]:
    """(result, wall s, CPU s) of one call."""
    c0, t0 = cpu_seconds(), time.perf_counter()
    result = fn()
    t1, c1 = time.perf_counter(), cpu_seconds()
    return result, t1 - t0, c1 - c0


# --------------------------------------------------------------------------- the machine


def _read(path: str) -> str:
    try:
        return Path(path).read_text()
    except OSError:
        return ""


def cpu_model() -> str:
    match = re.search(r"^model name\s*:\s*(.+)$", _read("/proc/cpuinfo"), re.MULTILINE)
    return match.group(1).strip() if match else (platform.processor() or "unknown")


def ram_gib() -> float | None:
    match = re.search(r"^MemTotal:\s*(\d+) kB", _read("/proc/meminfo"), re.MULTILINE)
    return int(match.group(1)) / 2**20 if match else None


def gpu_present() -> bool:
    return any(Path(p).exists() for p in ("/dev/nvidia0", "/dev/nvidiactl", "/dev/kfd"))


def cpu_ticks() -> tuple[int, int] | None:
    """(total, steal) jiffies of all CPUs from /proc/stat."""
    line = _read("/proc/stat").splitlines()[:1]
    if not line or not line[0].startswith("cpu "):
        return None
    values = [int(v) for v in line[0].split()[1:]]
    steal = values[7] if len(values) > 7 else 0
    return sum(values[:8]), steal


@dataclass
class Machine:
    """The machine and its load while a benchmark ran."""

    cpu: str
    cores: int
    ram_gib: float | None
    gpu: bool
    load_start: tuple[float, float, float]
    started: _dt.datetime
    load_end: tuple[float, float, float] | None = None
    steal_share: float | None = None
    extra: dict[str, str] = field(default_factory=dict)
    _ticks: tuple[int, int] | None = None

    @classmethod
    def now(cls) -> Machine:
        return cls(
            cpu=cpu_model(),
            cores=os.cpu_count() or 0,
            ram_gib=ram_gib(),
            gpu=gpu_present(),
            load_start=os.getloadavg(),
            started=_dt.datetime.now().astimezone(),
            _ticks=cpu_ticks(),
        )

    def finish(self) -> None:
        self.load_end = os.getloadavg()
        end = cpu_ticks()
        if self._ticks and end and end[0] > self._ticks[0]:
            self.steal_share = (end[1] - self._ticks[1]) / (end[0] - self._ticks[0])

    def lines(self) -> list[str]:
        """Markdown bullet lines describing the machine and its load."""
        ram = f"{self.ram_gib:.1f} GiB RAM" if self.ram_gib is not None else "RAM unknown"
        gpu = "a GPU device is present (not used)" if self.gpu else "no GPU"
        out = [
            f"- Machine: {self.cpu}, {self.cores} cores, {ram}, {gpu}",
            f"- Load average (1, 5, 15 min) at start: {_load(self.load_start)}"
            + (f"; at end: {_load(self.load_end)}" if self.load_end else ""),
        ]
        if self.steal_share is not None:
            out.append(f"- CPU time stolen by the hypervisor during the run: {100 * self.steal_share:.0f}% (/proc/stat)")
        out.append(
            f"- Python {platform.python_version()}, {platform.system()} {platform.release()}"
        )
        out += [f"- {k}: {v}" for k, v in self.extra.items()]
        return out


def _load(load: tuple[float, float, float]) -> str:
    return ", ".join(f"{x:.2f}" for x in load)


def versions(*modules: str) -> str:
    parts = []
    for name in modules:
        mod = sys.modules.get(name)
        version = getattr(mod, "__version__", None) if mod is not None else None
        if version:
            parts.append(f"{name} {version}")
    return ", ".join(parts)


# --------------------------------------------------------------------------- output


def command_line(module: str, argv: Sequence[str]) -> str:
    """The command as a user types it at the repo root."""
    return " ".join([".venv/bin/python", "-m", module, *(shlex.quote(a) for a in argv)])


def md_table(headers: Sequence[str], rows: Sequence[Sequence[object]], align: str | None = None) -> str:
    """A GitHub markdown table; ``align`` is one letter per column (l / r), default: first l, rest r."""
    if align is None:
        align = "l" + "r" * (len(headers) - 1)
    if len(align) != len(headers) or any(len(r) != len(headers) for r in rows):
        raise ValueError("every row needs one cell per header")
    sep = ["---:" if a == "r" else ":---" for a in align]
    lines = ["| " + " | ".join(str(h) for h in headers) + " |", "| " + " | ".join(sep) + " |"]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


def fmt(x: float, digits: int = 0) -> str:
    return f"{x:,.{digits}f}"


DOCS_PREAMBLE = """# Benchmarks

Figures of the parts of RbRL studio that cost time, each measured as a ratio against a
baseline timed in the same run (interleaved with it), because the machines these run on are
shared and noisy. Each section says the exact command, the date, the machine and its load.
Targets live here, not in the tests: `tests/benchmarks` only checks that each benchmark runs
in `--quick` mode and writes well-formed output.

Conventions: a figure is the median of its repeats, with the minimum beside it; "CPU" is the
CPU time of the benchmark's process and its children (ffmpeg), which a busy neighbour inflates
much less than wall time. Re-run a section with its command and `--write-docs`.
"""


def update_section(path: Path, heading: str, body: str) -> None:
    """Write ``## heading`` + body into a markdown file, replacing that section if present.

    A section runs from its ``## `` heading to the next ``## `` heading (outside fenced code)
    or the end of the file; other sections are left as they are. A missing file is created
    with the preamble.
    """
    title = f"## {heading}"
    text = path.read_text() if path.exists() else DOCS_PREAMBLE
    lines = text.splitlines()
    start = end = None
    fenced = False
    for i, line in enumerate(lines):
        if line.startswith("```"):
            fenced = not fenced
            continue
        if fenced or not line.startswith("## "):
            continue
        if start is None and line.rstrip() == title:
            start = i
        elif start is not None:
            end = i
            break
    section = [title, "", *body.strip("\n").splitlines(), ""]
    if start is None:
        while lines and not lines[-1].strip():
            lines.pop()
        lines += ["", *section]
    else:
        lines[start : end if end is not None else len(lines)] = section
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines).rstrip("\n") + "\n")


def wait_for_web_app(port: int, *, path: str = "/static/style.css", timeout_s: float = 60.0) -> None:
    """Until the web app on loopback `port` answers `path` (any status), or RuntimeError."""
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            httpx.get(f"http://127.0.0.1:{port}{path}", timeout=1)
            return
        except httpx.HTTPError:
            time.sleep(0.2)
    raise RuntimeError("the web app did not start")


def update_marked_section(path: Path, heading: str, start_marker: str, end_marker: str, section: str) -> None:
    """Replace what lies between `start_marker` and `end_marker` (markers included) with
    `section`, which begins and ends with them; or append `## heading` and the section.

    The heading stays outside the markers, so `update_section` rewriting another `## `
    section up to the next heading never takes a start marker with it. Nothing else in the
    file changes.
    """
    if not (section.lstrip().startswith(start_marker) and section.rstrip().endswith(end_marker)):
        raise ValueError("the section must begin and end with its markers")
    text = path.read_text() if path.exists() else DOCS_PREAMBLE
    start, end = text.find(start_marker), text.find(end_marker)
    if start >= 0 and end > start:
        text = text[:start] + section.strip("\n") + text[end + len(end_marker):]
    else:
        text = text.rstrip("\n") + f"\n\n## {heading}\n\n" + section.strip("\n") + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text if text.endswith("\n") else text + "\n")
    tmp.replace(path)
