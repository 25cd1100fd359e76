"""Clip and sample videos: served only to who may see them (a participant given the clip, a
participant of the sample's experiment, a logged-in researcher), by URLs nobody can count
through, with byte ranges so browsers can seek and loop, read from the database in chunks."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.clips import service as clip_service
from app.clips.service import ByteRange, RangeNotSatisfiable, parse_range
from app.conditions import RatingCondition
from app.models import Clip, Query, SampleVideo
from tests.app.conftest import login, set_test_password
from tests.conftest import Study, make_study


def served(client: TestClient, token: str) -> dict:
    r = client.get(f"/api/participant/{token}/next")
    assert r.status_code == 200, r.text
    return r.json()


def clip_url(client: TestClient, study: Study) -> str:
    return served(client, study.token)["clips"][0]["url"]


def test_whole_clip(client: TestClient, study: Study, real_clip) -> None:
    r = client.get(clip_url(client, study))
    assert r.status_code == 200
    assert r.headers["content-type"] == "video/mp4"
    assert r.headers["accept-ranges"] == "bytes"
    assert int(r.headers["content-length"]) == len(real_clip.video)
    assert r.content == real_clip.video


def test_range_request_gets_206_with_content_range(client: TestClient, study: Study, real_clip) -> None:
    size = len(real_clip.video)
    r = client.get(clip_url(client, study), headers={"Range": "bytes=0-99"})
    assert r.status_code == 206
    assert r.headers["content-range"] == f"bytes 0-99/{size}"
    assert r.content == real_clip.video[:100]
    r = client.get(clip_url(client, study), headers={"Range": "bytes=-10"})
    assert r.status_code == 206 and r.content == real_clip.video[-10:]
    r = client.get(clip_url(client, study), headers={"Range": "bytes=100-"})
    assert r.status_code == 206 and r.content == real_clip.video[100:]


def test_unsatisfiable_range_is_416(client: TestClient, study: Study, real_clip) -> None:
    r = client.get(clip_url(client, study), headers={"Range": f"bytes={len(real_clip.video)}-"})
    assert r.status_code == 416
    assert r.headers["content-range"] == f"bytes */{len(real_clip.video)}"


def test_a_clip_is_served_only_to_the_participant_it_was_given_to(client: TestClient, study: Study) -> None:
    mine = served(client, study.token)
    url = mine["clips"][0]["url"]
    ref = url.rsplit("/", 1)[1]
    # The other participant of the same run, with the same ref under their own token: no.
    assert client.get(f"/api/participant/{study.other_token}/clips/{ref}").status_code == 404
    # An unknown token: no.
    assert client.get(f"/api/participant/nope/clips/{ref}").status_code == 404
    # Their own clip: yes, and mine stays mine after I answer it.
    theirs = served(client, study.other_token)["clips"][0]["url"]
    assert client.get(theirs).status_code == 200
    assert client.get(url.replace(study.token, study.other_token)).status_code == 404
    r = client.post(f"/api/participant/{study.token}/labels",
                    json={"id": "answer-0001", "query_id": mine["query_id"], "rating": 1})
    assert r.status_code == 201, r.text
    assert client.get(url).status_code == 200


def test_a_clip_not_yet_shown_to_anyone_is_not_served(
    client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    served(client, study.token)
    key = client.app.state.clip_url_key  # type: ignore[attr-defined]
    with session_factory() as session:
        pending = session.scalars(select(Query).where(Query.participant_id.is_(None))).first()
        assert pending is not None
        ref = clip_service.clip_ref(key, pending.clip_a_id)
    # Even with the right MAC: no query of this participant holds it.
    assert client.get(f"/api/participant/{study.token}/clips/{ref}.mp4").status_code == 404


@pytest.mark.parametrize(
    "ref",
    ["1", "abc", "1-AAAAAAAAAAAAAAAAAAAAAA", "99999999999999999-AAAAAAAAAAAAAAAAAAAAAA", "..%2F..%2Fetc%2Fpasswd",
     "-9223372036854775809"],
)
def test_a_ref_this_server_did_not_make_is_404(client: TestClient, study: Study, ref: str) -> None:
    served(client, study.token)
    r = client.get(f"/api/participant/{study.token}/clips/{ref}.mp4")
    assert r.status_code == 404
    assert r.headers["content-type"] == "application/json"


def test_refs_cannot_be_counted_through(client: TestClient, study: Study) -> None:
    """The id is in the ref, but not enough to make another: the next id with this MAC is refused."""
    url = clip_url(client, study)
    clip_id, mac = url.rsplit("/", 1)[1].removesuffix(".mp4").split("-", 1)
    assert client.get(url.replace(f"{clip_id}-{mac}", f"{int(clip_id) + 1}-{mac}")).status_code == 404


def test_the_bare_clip_url_needs_the_researcher_s_login(
    client: TestClient, study: Study, session_factory: sessionmaker[Session], real_clip
) -> None:
    url = clip_url(client, study)
    ref = url.rsplit("/", 1)[1]
    for path in (f"/clips/{ref}", "/clips/1.mp4"):
        r = client.get(path, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"].startswith("/login")
        assert client.get(path, headers={"Accept": "application/json"}, follow_redirects=False).status_code == 401
    set_test_password(session_factory)
    assert login(client).status_code == 303
    r = client.get(f"/clips/{ref}", headers={"Range": "bytes=0-9"})
    assert r.status_code == 206 and r.content == real_clip.video[:10]
    assert client.get("/clips/1.mp4").status_code == 404  # the old sequential URL names nothing


@pytest.fixture
def samples(session_factory: sessionmaker[Session], study: Study, real_segment, real_clip) -> tuple[int, int]:
    """One sample video in the study's experiment, one in another experiment."""
    other = make_study(session_factory, condition=RatingCondition(n_classes=2), segment=real_segment, clip=real_clip)
    with session_factory() as session:
        ids = []
        for experiment_id in (study.experiment_id, other.experiment_id):
            sample = SampleVideo(experiment_id=experiment_id, desired=True, caption="", video=real_clip.video)
            session.add(sample)
            session.flush()
            ids.append(sample.id)
        session.commit()
    return ids[0], ids[1]


def test_sample_videos_only_to_participants_of_their_experiment(
    client: TestClient, study: Study, samples: tuple[int, int], real_clip
) -> None:
    mine, other_experiment_s = samples
    url = clip_service.participant_sample_url(study.token, mine)
    r = client.get(url)
    assert r.status_code == 200 and r.content == real_clip.video
    r = client.get(url, headers={"Range": "bytes=5-14"})
    assert r.status_code == 206 and r.content == real_clip.video[5:15]
    assert client.get(clip_service.participant_sample_url(study.token, other_experiment_s)).status_code == 404
    assert client.get(clip_service.participant_sample_url("nope", mine)).status_code == 404
    assert client.get(f"/samples/{mine}.mp4").status_code == 404  # no URL for anyone any more


def test_large_videos_are_read_in_chunks(
    session_factory: sessionmaker[Session], study: Study, real_clip
) -> None:
    """Each chunk is one query of a short session; the bytes come out whole, ranges too."""
    video = bytes(range(256)) * 4000  # 1 MB, four chunks of 256 KiB
    with session_factory() as session:
        sample = SampleVideo(experiment_id=study.experiment_id, desired=True, caption="", video=video)
        session.add(sample)
        session.commit()
        info = clip_service.sample_for_experiment(session, experiment_id=study.experiment_id, sample_id=sample.id)
    assert info.size == len(video)
    chunks = list(clip_service.read_chunks(session_factory, info, 0, info.size - 1))
    assert [len(c) for c in chunks] == [clip_service.CHUNK_BYTES] * 3 + [len(video) - 3 * clip_service.CHUNK_BYTES]
    assert b"".join(chunks) == video
    start, end = clip_service.CHUNK_BYTES - 5, 2 * clip_service.CHUNK_BYTES + 7  # across two boundaries
    assert b"".join(clip_service.read_chunks(session_factory, info, start, end)) == video[start : end + 1]


def test_a_video_gone_meanwhile_ends_its_stream_early(session_factory: sessionmaker[Session], study: Study) -> None:
    with session_factory() as session:
        clip = session.scalars(select(Clip)).first()
        assert clip is not None
        info = clip_service.clip_for_researcher(session, clip_id=clip.id)
    chunks = clip_service.read_chunks(session_factory, info, 0, info.size - 1, chunk_bytes=100)
    assert len(next(chunks)) == 100
    with session_factory() as session:
        session.execute(Clip.__table__.update().where(Clip.id == info.id).values(video=b""))
        session.commit()
    assert list(chunks) == []


@pytest.mark.parametrize(
    ("header", "expected"),
    [
        (None, None),
        ("bytes=0-0", ByteRange(0, 0)),
        ("bytes=10-", ByteRange(10, 99)),
        ("bytes=-5", ByteRange(95, 99)),
        ("bytes=-500", ByteRange(0, 99)),
        ("bytes=90-500", ByteRange(90, 99)),
        ("bytes=0-1,5-6", None),  # multi-range: whole body is allowed
        ("items=0-1", None),
    ],
)
def test_parse_range(header: str | None, expected: ByteRange | None) -> None:
    assert parse_range(header, 100) == expected


@pytest.mark.parametrize("header", ["bytes=100-", "bytes=50-10", "bytes=-0"])
def test_parse_range_unsatisfiable(header: str) -> None:
    with pytest.raises(RangeNotSatisfiable):
        parse_range(header, 100)


@pytest.mark.parametrize(
    "path",
    ["/api/participant/{token}/samples/99999999999999999.mp4",
     "/api/participant/{token}/samples/99999999999999999999999.mp4",
     "/api/participant/{token}/samples/-9223372036854775809.mp4"],
)
def test_ids_beyond_the_database_range_are_4xx(client: TestClient, study: Study, path: str) -> None:
    r = client.get(path.format(token=study.token))
    assert r.status_code in (404, 422)
    assert r.headers["content-type"] == "application/json"
