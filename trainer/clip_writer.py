"""Rendering and queueing clips in a separate process, so the learner never waits for them.

The feedback loop picks which segments to ask about; a `ClipWriter` process renders them
(MuJoCo through EGL), encodes the video, and writes segment, clip and query rows to the
database itself. The learner only hands over arrays.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
from dataclasses import dataclass
from typing import Any

from run_settings.sections import RenderConfig
from trainer.rl.segments import SegmentData

log = logging.getLogger(__name__)

_STOP = None
# Added to the clip process's niceness (0..19; higher yields the CPU sooner).
CLIP_NICENESS = 5


@dataclass(frozen=True)
class ClipJob:
    """One query to render and queue: one segment for a rating, two for a preference."""

    kind: str
    segments: tuple[SegmentData, ...]
    score: float


@dataclass(frozen=True)
class _Target:
    database_url: str
    run_id: int
    env_id: str
    env_kwargs: dict[str, Any]
    render: RenderConfig


def write_job(session: Any, renderer: Any, run_id: int, job: ClipJob) -> int:
    """Render a job's segments, store them with their clips and queue the query; returns its id."""
    from trainer import store

    clip_ids = []
    for segment in job.segments:
        clip = renderer.render_clip(segment.qpos, segment.qvel)
        row = store.save_segment(session, run_id=run_id, segment=segment)
        clip_ids.append(store.save_clip(session, segment_id=row.id, clip=clip).id)
    query = store.enqueue_query(
        session,
        run_id=run_id,
        kind=job.kind,
        clip_a_id=clip_ids[0],
        clip_b_id=clip_ids[1] if len(clip_ids) > 1 else None,
        score=job.score,
    )
    # Commit each query as soon as it is ready, so a participant can start at once.
    session.commit()
    return query.id


def _serve(target: _Target, jobs: mp.Queue, done: mp.Queue) -> None:  # pragma: no cover - child process
    import signal

    # Ctrl-C reaches the whole process group; the parent stops this process with a sentinel
    # once the jobs already submitted are written, so it ignores the signal itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Taken first: a parent that dies during our start-up is still noticed below.
    parent = mp.parent_process()
    # A bounded share of the machine: clips are made ahead into a queue, while the learner is
    # the path that sets the run's speed. On busy cores the learner goes first (niceness), and
    # llvmpipe (GPU-less hosts) rasterises on one thread, not one per core. Set before the GL
    # context exists.
    os.environ.setdefault("LP_NUM_THREADS", "1")
    os.nice(CLIP_NICENESS)
    import trainer  # noqa: F401  (sets MUJOCO_GL before mujoco loads)
    from app.db import make_engine, make_session_factory
    from trainer.rl.envs import route_mujoco_warnings
    from trainer.rl.render import SegmentRenderer

    route_mujoco_warnings()
    engine = make_engine(target.database_url)
    factory = make_session_factory(engine)
    with SegmentRenderer(target.env_id, target.env_kwargs, target.render) as renderer:
        while True:
            try:
                job = jobs.get(timeout=1.0)
            except queue.Empty:
                if parent is None or not parent.is_alive():
                    break  # the worker died (kill -9): don't linger as an orphan
                continue
            if job is _STOP:
                break
            try:
                with factory() as session:
                    done.put(("ok", write_job(session, renderer, target.run_id, job)))
            except Exception as exc:  # report, keep serving: one bad clip must not stop the study
                log.exception("clip job failed")
                done.put(("error", repr(exc)))
    engine.dispose()


class ClipWriter:
    """A child process that renders and queues clips for one run."""

    def __init__(
        self, *, database_url: str, run_id: int, env_id: str, env_kwargs: dict[str, Any], render: RenderConfig
    ) -> None:
        # spawn, not fork: the parent holds torch threads and GL state that must not be copied.
        context = mp.get_context("spawn")
        self._jobs: mp.Queue = context.Queue()
        self._done: mp.Queue = context.Queue()
        self._process = context.Process(
            target=_serve,
            args=(_Target(database_url, run_id, env_id, env_kwargs, render), self._jobs, self._done),
            name=f"clips-run-{run_id}",
            daemon=True,
        )
        self._process.start()
        self._in_flight = 0
        self.errors: list[str] = []

    def submit(self, job: ClipJob) -> None:
        if not self._process.is_alive():
            raise RuntimeError(f"the clip process has stopped (exit code {self._process.exitcode})")
        self._jobs.put(job)
        self._in_flight += 1

    @property
    def alive(self) -> bool:
        return self._process.is_alive()

    @property
    def in_flight(self) -> int:
        """Jobs submitted and not yet written to the database."""
        while True:
            try:
                status, detail = self._done.get_nowait()
            except queue.Empty:
                return self._in_flight
            self._in_flight -= 1
            if status == "error":
                self.errors.append(str(detail))

    def close(self, timeout_s: float = 30.0) -> None:
        """Finish the jobs already submitted, then stop the process."""
        if self._process.is_alive():
            self._jobs.put(_STOP)
            self._process.join(timeout_s)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()

    def __enter__(self) -> ClipWriter:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
