"""Clip and sample videos from a real server (a uvicorn process): a participant's URLs serve only
what they were given, nothing is served by a sequential id, and ten concurrent downloads of a
20 MB sample do not hold the video ten times in the server's memory."""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition
from app.models import Query, SampleVideo
from app.settings import Settings
from tests.conftest import Study, free_port, make_study
from tests.integration.processes import RESEARCHER_PASSWORD, start_server

_CSRF = re.compile(r'name="csrf_token" value="([^"]*)"')


def _served(http: httpx.Client, token: str) -> dict:
    r = http.get(f"/api/participant/{token}/next")
    assert r.status_code == 200, r.text
    return r.json()


def _sample(session_factory: sessionmaker[Session], experiment_id: int, video: bytes) -> int:
    with session_factory() as session:
        sample = SampleVideo(experiment_id=experiment_id, desired=True, caption="", video=video)
        session.add(sample)
        session.commit()
        return sample.id


@pytest.mark.slow  # a real server process
def test_clips_and_samples_are_served_only_to_who_may_see_them(
    settings: Settings, session_factory: sessionmaker[Session], real_segment, real_clip, tmp_path: Path
) -> None:
    mine: Study = make_study(session_factory, condition=RatingCondition(n_classes=2), segment=real_segment,
                             clip=real_clip)
    other: Study = make_study(session_factory, condition=RatingCondition(n_classes=2), segment=real_segment,
                              clip=real_clip)
    my_sample = _sample(session_factory, mine.experiment_id, real_clip.video)
    other_sample = _sample(session_factory, other.experiment_id, real_clip.video)
    server = start_server(database_url=settings.database_url, data_dir=settings.data_dir, port=free_port(),
                          log_path=tmp_path / "server.log")
    try:
        with httpx.Client(base_url=server.base_url, timeout=30) as http:
            url = _served(http, mine.token)["clips"][0]["url"]
            # All a player needs: no cookie, ranges work.
            assert http.get(url).content == real_clip.video
            r = http.get(url, headers={"Range": "bytes=10-19"})
            assert r.status_code == 206 and r.content == real_clip.video[10:20]

            # Another experiment's clip, given to its participant: not through my token, not by id.
            theirs = _served(http, other.token)["clips"][0]
            their_ref = theirs["url"].rsplit("/", 1)[1]
            assert http.get(f"/api/participant/{mine.token}/clips/{their_ref}").status_code == 404
            for path in (f"/clips/{theirs['id']}.mp4", f"/clips/{their_ref}"):
                r = http.get(path)  # the researcher's URL: without a login, the login page
                assert r.status_code != 200 or "video" not in r.headers.get("content-type", ""), path
            # A clip nobody was shown yet, by its sequential id: nothing.
            with session_factory() as session:
                pending = session.scalars(
                    select(Query).where(Query.run_id == other.run_id, Query.participant_id.is_(None))
                ).first()
                assert pending is not None
            r = http.get(f"/clips/{pending.clip_a_id}.mp4")
            assert "video" not in r.headers.get("content-type", "")

            # Sample videos: only to participants of their experiment.
            assert http.get(f"/api/participant/{mine.token}/samples/{my_sample}.mp4").content == real_clip.video
            assert http.get(f"/api/participant/{mine.token}/samples/{other_sample}.mp4").status_code == 404
            assert http.get(f"/samples/{other_sample}.mp4").status_code == 404

        # A logged-in researcher sees any clip by its researcher URL.
        with httpx.Client(base_url=server.base_url, timeout=30) as researcher:
            token = _CSRF.search(researcher.get("/login").text)
            assert token is not None
            r = researcher.post("/login", data={"csrf_token": token.group(1), "username": "researcher",
                                                "password": RESEARCHER_PASSWORD, "next": "/"})
            assert r.status_code in (200, 303), r.text
            r = researcher.get(f"/clips/{their_ref}")
            assert r.status_code == 200 and r.content == real_clip.video
            assert researcher.get(f"/clips/{theirs['id']}.mp4").status_code == 404
    finally:
        server.cleanup()


def _peak_rss_mb(pid: int) -> float:
    """The process's peak resident memory so far (VmHWM), in MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


@pytest.mark.slow
def test_ten_concurrent_downloads_of_a_20_mb_sample_stream_from_the_database(
    settings: Settings, session_factory: sessionmaker[Session], real_segment, real_clip, tmp_path: Path
) -> None:
    study = make_study(session_factory, condition=RatingCondition(n_classes=2), segment=real_segment, clip=real_clip)
    video = real_clip.video + bytes(range(256)) * (20 * 1024 * 1024 // 256)
    sample_id = _sample(session_factory, study.experiment_id, video)
    url = f"/api/participant/{study.token}/samples/{sample_id}.mp4"
    server = start_server(database_url=settings.database_url, data_dir=settings.data_dir, port=free_port(),
                          log_path=tmp_path / "server.log")
    try:
        with httpx.Client(base_url=server.base_url, timeout=60) as http:
            assert http.get(url).content == video  # one download first: the process is warm
        before = _peak_rss_mb(server.pid)
        results: list[bytes] = []
        barrier = threading.Barrier(10)

        def download() -> None:
            with httpx.Client(base_url=server.base_url, timeout=120) as client, client.stream("GET", url) as r:
                barrier.wait()  # all ten requests are open before any is read
                parts = []
                for part in r.iter_bytes():
                    parts.append(part)
                    time.sleep(0.001)  # a slower reader than the loopback: the server must wait
                results.append(b"".join(parts))

        threads = [threading.Thread(target=download) for _ in range(10)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=300)
        assert len(results) == 10 and all(r == video for r in results)
        grew = _peak_rss_mb(server.pid) - before
        print(f"peak RSS of the server grew by {grew:.1f} MB with ten concurrent 20 MB downloads")
        # Before streaming, each download held the whole video and copies of it: 358 MB more on
        # SQLite (measured). Now what grows is bounded by the pool and thread pool, not the video.
        assert grew < 80, f"the server's peak memory grew by {grew:.0f} MB"
    finally:
        server.cleanup()
