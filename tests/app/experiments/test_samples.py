"""Sample videos: uploaded (an MP4 within the size limit, nothing else), taken from a rendered clip,
fixed once the experiment starts, captions without NUL."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.experiments import uploads
from app.models import Experiment, SampleVideo, utcnow
from tests.app.conftest import page_csrf
from tests.app.experiments.test_forms import count, create
from tests.app.experiments.test_uploads import mp4_header_then_html
from trainer.rl.render import EncodedClip


def upload(client: TestClient, experiment_id: int, video: bytes, *, desired: str = "desired", name: str = "a.mp4") -> Any:
    token = page_csrf(client, f"/experiments/{experiment_id}")
    return client.post(
        f"/experiments/{experiment_id}/samples",
        data={"csrf_token": token, "desired": desired, "caption": "a clean backflip"},
        files={"video": (name, video, "video/mp4")},
        follow_redirects=False,
    )


def test_upload_sample_video(
    researcher_client: TestClient, session_factory: sessionmaker[Session], real_clip: EncodedClip  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    assert upload(researcher_client, experiment_id, real_clip.video).status_code == 303
    assert upload(researcher_client, experiment_id, real_clip.video, desired="undesired").status_code == 303
    with session_factory() as session:
        samples = session.scalars(select(SampleVideo).order_by(SampleVideo.id)).all()
        assert [(s.desired, s.caption, s.mime_type) for s in samples] == [
            (True, "a clean backflip", "video/mp4"), (False, "a clean backflip", "video/mp4"),
        ]
        first = samples[0].id
    video = researcher_client.get(f"/experiments/{experiment_id}/samples/{first}.mp4")
    assert video.status_code == 200 and video.content == real_clip.video
    assert video.headers["content-type"] == "video/mp4"
    researcher_client.cookies.clear()
    assert researcher_client.get(f"/experiments/{experiment_id}/samples/{first}.mp4", follow_redirects=False).status_code == 303


@pytest.mark.parametrize(
    "video",
    [b"", b"GIF89a" + b"\0" * 100, b"\0\0\0\x18moov" + b"\0" * 100, b"<html>" * 20, b"\0\0\0\x18ftyp"],
)
def test_upload_of_a_non_mp4_is_refused(
    researcher_client: TestClient, session_factory: sessionmaker[Session], video: bytes  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    response = upload(researcher_client, experiment_id, video, name="clip.mp4")
    assert response.status_code == 422
    assert "not an MP4 video" in response.text or "choose a video file" in response.text
    assert count(session_factory, SampleVideo) == 0


def test_upload_of_an_mp4_header_before_html_is_refused(
    researcher_client: TestClient, session_factory: sessionmaker[Session], real_clip: EncodedClip  # noqa: F811
) -> None:
    fake = mp4_header_then_html(real_clip.video)
    assert uploads.is_mp4(fake)  # the header alone would let it through
    experiment_id = create(researcher_client)
    before = count(session_factory, SampleVideo)
    response = upload(researcher_client, experiment_id, fake, name="clip.mp4")
    assert response.status_code == 422
    assert "not an MP4 video" in response.text
    assert count(session_factory, SampleVideo) == before


def test_upload_over_the_size_limit_is_refused(
    researcher_client: TestClient, session_factory: sessionmaker[Session],  # noqa: F811
    real_clip: EncodedClip, monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(uploads, "MAX_SAMPLE_BYTES", len(real_clip.video) - 1)
    experiment_id = create(researcher_client)
    response = upload(researcher_client, experiment_id, real_clip.video)
    assert response.status_code in (413, 422)
    assert "at most" in response.text or "larger than" in response.text
    assert count(session_factory, SampleVideo) == 0


def test_samples_fixed_after_start(
    researcher_client: TestClient, session_factory: sessionmaker[Session], real_clip: EncodedClip  # noqa: F811
) -> None:
    experiment_id = create(researcher_client)
    assert upload(researcher_client, experiment_id, real_clip.video).status_code == 303
    with session_factory() as session:
        session.get(Experiment, experiment_id).started_at = utcnow()  # type: ignore[union-attr]
        session.commit()
        sample_id = session.scalar(select(SampleVideo.id))
    assert upload(researcher_client, experiment_id, real_clip.video).status_code == 409
    token = page_csrf(researcher_client)
    response = researcher_client.post(
        f"/experiments/{experiment_id}/samples/{sample_id}/delete", data={"csrf_token": token}
    )
    assert response.status_code == 409
    assert count(session_factory, SampleVideo) == 1


def test_a_rendered_clip_becomes_a_sample_video(
    researcher_client: TestClient, session_factory: sessionmaker[Session], study  # noqa: F811
) -> None:
    from app.models import Clip

    experiment_id = create(researcher_client)
    with session_factory() as session:
        clip = session.scalars(select(Clip).order_by(Clip.id)).first()
        clip_id, segment_id, video = clip.id, clip.segment_id, clip.video
    token = page_csrf(researcher_client, f"/experiments/{experiment_id}")
    response = researcher_client.post(
        f"/experiments/{experiment_id}/samples/from-clip",
        data={"csrf_token": token, "clip_id": str(clip_id), "desired": "undesired", "caption": "falls over"},
        follow_redirects=False,
    )
    assert response.status_code == 303
    with session_factory() as session:
        sample = session.scalars(select(SampleVideo)).one()
        assert (sample.desired, sample.caption, sample.segment_id, sample.video) == (False, "falls over", segment_id, video)
    for bad in ("999999", "abc", ""):
        r = researcher_client.post(f"/experiments/{experiment_id}/samples/from-clip",
                                   data={"csrf_token": token, "clip_id": bad, "desired": "desired"})
        assert r.status_code in (404, 422)
    assert count(session_factory, SampleVideo) == 1


def test_a_sample_video_caption_with_nul_is_a_422_and_stores_nothing(
    researcher_client: TestClient, session_factory: sessionmaker[Session], real_clip: Any
) -> None:
    experiment_id = create(researcher_client)
    token = page_csrf(researcher_client, f"/experiments/{experiment_id}")
    response = researcher_client.post(
        f"/experiments/{experiment_id}/samples",
        data={"csrf_token": token, "desired": "desired", "caption": "a clean\x00 backflip"},
        files={"video": ("a.mp4", real_clip.video, "video/mp4")},
        follow_redirects=False,
    )
    assert response.status_code == 422 and "NUL" in response.text
    with session_factory() as session:
        assert session.scalar(select(func.count(SampleVideo.id))) == 0
