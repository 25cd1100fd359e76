"""Serving clip and sample videos: who may see which, URLs nobody can count through, HTTP range
requests so browsers can seek and loop, and bodies read from the database in chunks.

A clip's URL names it by a *ref*, ``{id}-{mac}``: the MAC (HMAC-SHA256 of the id under a key
kept in ``ServerSecret``, so every web process makes and checks the same) cannot be made
without the key, so refs cannot be guessed or counted through, and no table holds them. A
participant's URL sits under their token and serves a clip only if one of their queries holds
it; the researcher's URL needs their login. The URL in the API's answer is all a player needs:
no cookie, so scripted raters and range requests work.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import re
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass

from sqlalchemy import func, or_, select
from sqlalchemy.orm import Session, sessionmaker

from app.errors import NotFound
from app.models import ClassAnchor, Clip, Participant, Query, SampleVideo

_RANGE = re.compile(r"^bytes=(\d*)-(\d*)$")
_REF = re.compile(r"^(\d{1,19})-([A-Za-z0-9_-]{22})$")
# The ServerSecret row the clip URL key comes from.
CLIP_KEY_SECRET = "clip_url_key"
# Bytes read from the database per query while streaming: a download holds about this much.
CHUNK_BYTES = 256 * 1024


class RangeNotSatisfiable(Exception):
    pass


@dataclass(frozen=True)
class ByteRange:
    start: int
    end: int  # inclusive


@dataclass(frozen=True)
class Video:
    """A stored video, without its bytes: what to stream, and how big it is."""

    model: type[Clip] | type[SampleVideo] | type[ClassAnchor]
    id: int
    size: int
    mime_type: str


# --- refs -----------------------------------------------------------------------------------


def url_key(secret: str) -> bytes:
    """The MAC key of clip refs, from the server secret named CLIP_KEY_SECRET."""
    return hashlib.sha256(b"rbrl-clip-url\x00" + secret.encode()).digest()


def _mac(key: bytes, clip_id: int) -> str:
    digest = hmac.new(key, f"clip:{clip_id}".encode(), hashlib.sha256).digest()[:16]
    return base64.urlsafe_b64encode(digest).rstrip(b"=").decode("ascii")


def clip_ref(key: bytes, clip_id: int) -> str:
    return f"{clip_id}-{_mac(key, clip_id)}"


def clip_id_of(key: bytes, ref: str) -> int:
    """The clip id a ref names; NotFound for a ref this server did not make."""
    match = _REF.match(ref)
    if match is None or not hmac.compare_digest(match.group(2), _mac(key, int(match.group(1)))):
        raise NotFound("unknown clip")
    return int(match.group(1))


def participant_clip_url(key: bytes, token: str, clip_id: int) -> str:
    return f"/api/participant/{token}/clips/{clip_ref(key, clip_id)}.mp4"


def researcher_clip_url(key: bytes, clip_id: int) -> str:
    return f"/clips/{clip_ref(key, clip_id)}.mp4"


def participant_sample_url(token: str, sample_id: int) -> str:
    return f"/api/participant/{token}/samples/{sample_id}.mp4"


# --- who may see which ----------------------------------------------------------------------


def _video(
    session: Session, model: type[Clip] | type[SampleVideo] | type[ClassAnchor], video_id: int, *where: object
) -> Video:
    row = session.execute(
        select(func.length(model.video), model.mime_type).where(model.id == video_id, *where)  # type: ignore[arg-type]
    ).first()
    if row is None:
        raise NotFound({Clip: "unknown clip", SampleVideo: "unknown sample video"}.get(model, "unknown anchor"))
    return Video(model, video_id, int(row[0] or 0), row[1])


def clip_for_participant(session: Session, *, participant: Participant, clip_id: int) -> Video:
    """A clip one of this participant's queries holds (served to them, answered or not); else
    NotFound, as for a clip that does not exist."""
    given = (
        select(Query.id)
        .where(Query.participant_id == participant.id, or_(Query.clip_a_id == clip_id, Query.clip_b_id == clip_id))
        .limit(1)
    )
    if session.scalar(given) is None:
        raise NotFound("unknown clip")
    return _video(session, Clip, clip_id)


def clip_for_researcher(session: Session, *, clip_id: int) -> Video:
    return _video(session, Clip, clip_id)


def sample_for_experiment(session: Session, *, experiment_id: int, sample_id: int) -> Video:
    """A sample video of this experiment (for its participants, and its researchers)."""
    return _video(session, SampleVideo, sample_id, SampleVideo.experiment_id == experiment_id)


def anchor_for_experiment(session: Session, *, experiment_id: int, anchor_id: int) -> Video:
    """A class anchor of this experiment (app.raters.anchors), for its participants and researchers."""
    return _video(session, ClassAnchor, anchor_id, ClassAnchor.experiment_id == experiment_id)


# --- bytes ----------------------------------------------------------------------------------


def parse_range(header: str | None, size: int) -> ByteRange | None:
    """The single byte range asked for, None for the whole body (no or unusable header).

    Raises RangeNotSatisfiable for a well-formed range outside the body.
    """
    if not header:
        return None
    match = _RANGE.match(header.strip())
    if match is None:
        return None  # multi-range or another unit: RFC 9110 lets us answer with the whole body
    first, last = match.groups()
    if first == "" and last == "":
        return None
    if first == "":  # suffix range: the last N bytes
        length = int(last)
        if length == 0:
            raise RangeNotSatisfiable()
        return ByteRange(max(size - length, 0), size - 1)
    start = int(first)
    end = size - 1 if last == "" else min(int(last), size - 1)
    if start >= size or end < start:
        raise RangeNotSatisfiable()
    return ByteRange(start, end)


def read_chunks(
    session_factory: sessionmaker[Session], video: Video, start: int, end: int, *, chunk_bytes: int = CHUNK_BYTES
) -> Iterator[bytes]:
    """Bytes start..end (inclusive) of a stored video, CHUNK_BYTES at a time, each read by its
    own short session: a download holds one chunk, and no database connection while the client
    reads it. A video deleted meanwhile ends the body early."""
    position = start
    while position <= end:
        length = min(chunk_bytes, end - position + 1)
        with session_factory() as session:
            chunk = _read(session, video, position, length)
        if not chunk:
            return
        yield chunk
        position += len(chunk)


def _read(session: Session, video: Video, offset: int, length: int) -> bytes:
    """`length` bytes of the video from `offset` ('' once it is gone)."""
    if session.get_bind().dialect.name == "sqlite":
        # substr() would make SQLite load the whole blob for every chunk; its blob I/O reads
        # only the pages asked for (the id is the table's rowid).
        raw = session.connection().connection.driver_connection
        try:
            with raw.blobopen(video.model.__tablename__, "video", video.id, readonly=True) as blob:
                if offset >= len(blob):  # it shrank meanwhile
                    return b""
                blob.seek(offset)
                return bytes(blob.read(length))
        except sqlite3.OperationalError:  # the row is gone
            return b""
    chunk = session.scalar(select(func.substr(video.model.video, offset + 1, length)).where(video.model.id == video.id))
    return bytes(chunk or b"")
