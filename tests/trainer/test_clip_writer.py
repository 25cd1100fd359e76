"""The clip process renders and queues clips while the learner goes on, and never outlives it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.models import Clip, Query
from app.settings import Settings
from run_settings.sections import RenderConfig
from trainer.clip_writer import CLIP_NICENESS, ClipJob, ClipWriter
from trainer.rl.render import decode_mp4

pytestmark = pytest.mark.slow


def test_jobs_become_queued_queries_with_their_clips(
    settings: Settings, session_factory: sessionmaker[Session], study, real_segment
) -> None:
    with ClipWriter(database_url=settings.database_url, run_id=study.run_id, env_id="HalfCheetah-v5",
                    env_kwargs={}, render=RenderConfig()) as clips:
        clips.submit(ClipJob("rating", (real_segment,), 0.5))
        clips.submit(ClipJob("preference", (real_segment, real_segment), 0.25))
        deadline = time.monotonic() + 120
        while clips.in_flight and time.monotonic() < deadline:
            time.sleep(0.1)
        assert clips.in_flight == 0 and clips.errors == []
        # It yields the CPU to the learner when the cores are busy.
        pid = clips._process.pid
        assert pid is not None
        assert os.getpriority(os.PRIO_PROCESS, pid) == os.getpriority(os.PRIO_PROCESS, 0) + CLIP_NICENESS
    with session_factory() as session:
        queries = session.scalars(select(Query).where(Query.score.in_([0.5, 0.25])).order_by(Query.id)).all()
        assert [(q.kind, q.status, q.clip_b_id is not None) for q in queries] == [
            ("rating", "pending", False), ("preference", "pending", True),
        ]
        clip = session.get(Clip, queries[0].clip_a_id)
        assert decode_mp4(clip.video).shape == (30, 256, 256, 3)


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_the_clip_process_exits_when_its_worker_is_killed(settings: Settings, study) -> None:
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(os.getcwd())!r})
        from tests.conftest import record_segment
        from run_settings.sections import RenderConfig
        from trainer.clip_writer import CLIP_NICENESS, ClipJob, ClipWriter
        clips = ClipWriter(database_url={settings.database_url!r}, run_id={study.run_id}, env_id="HalfCheetah-v5",
                           env_kwargs={{}}, render=RenderConfig())
        clips.submit(ClipJob("rating", (record_segment(),), 0.0))
        while clips.in_flight:  # the clip process is up and serving
            time.sleep(0.1)
        print(clips._process.pid, flush=True)
        time.sleep(600)
    """)
    worker = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    child = int(worker.stdout.readline())
    os.kill(worker.pid, signal.SIGKILL)
    worker.wait()
    deadline = time.monotonic() + 30  # it looks for its parent every second
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            return
        # A zombie counts as gone: it has exited and only waits to be reaped by init.
        with open(f"/proc/{child}/stat") as stat:
            if stat.read().split()[2] == "Z":
                return
        time.sleep(0.2)
    os.kill(child, signal.SIGKILL)
    raise AssertionError("the clip process outlived its worker")
