"""GET /clips/{id}.mp4: content type and byte ranges, so browsers can seek and loop."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from app.services.clips import ByteRange, RangeNotSatisfiable, parse_range
from tests.conftest import Study


def clip_url(client: TestClient, study: Study) -> str:
    return client.get(f"/api/participant/{study.token}/next").json()["clips"][0]["url"]


def test_whole_clip(client: TestClient, study: Study, real_clip) -> None:
    r = client.get(clip_url(client, study))
    assert r.status_code == 200
    assert r.headers["content-type"] == "video/mp4"
    assert r.headers["accept-ranges"] == "bytes"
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


@pytest.mark.parametrize("path", ["/clips/999999.mp4", "/clips/abc.mp4", "/clips/..%2F..%2Fetc%2Fpasswd.mp4"])
def test_unknown_or_malformed_clip_is_4xx(client: TestClient, study: Study, path: str) -> None:
    r = client.get(path)
    assert r.status_code in (404, 422)
    assert r.headers["content-type"] == "application/json"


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
    ["/clips/99999999999999999.mp4", "/samples/99999999999999999.mp4", "/clips/-9223372036854775809.mp4",
     "/samples/99999999999999999999999.mp4"],
)
def test_ids_beyond_the_database_range_are_4xx(client: TestClient, study: Study, path: str) -> None:
    r = client.get(path)
    assert r.status_code in (404, 422)
    assert r.headers["content-type"] == "application/json"
