"""Serving clip videos, with HTTP range requests so browsers can seek and loop."""

from __future__ import annotations

import re
from dataclasses import dataclass

from sqlalchemy.orm import Session

from app.errors import NotFound
from app.models import Clip

_RANGE = re.compile(r"^bytes=(\d*)-(\d*)$")


class RangeNotSatisfiable(Exception):
    pass


@dataclass(frozen=True)
class ByteRange:
    start: int
    end: int  # inclusive


def get_clip(session: Session, *, clip_id: int) -> Clip:
    clip = session.get(Clip, clip_id)
    if clip is None:
        raise NotFound(f"unknown clip {clip_id}")
    return clip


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
