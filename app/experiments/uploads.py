"""Checks of an uploaded video (a sample video or a class anchor) before it is stored: its size, an
MP4 header, and a frame that FFmpeg decodes."""

from __future__ import annotations

import io

MAX_SAMPLE_BYTES = 20 * 1024 * 1024


def is_mp4(data: bytes) -> bool:
    """Whether ``data`` starts like an ISO base media (MP4) file: a first box of type ``ftyp``."""
    if len(data) < 16 or data[4:8] != b"ftyp":
        return False
    size = int.from_bytes(data[0:4], "big")
    return size == 1 or 16 <= size <= min(len(data), 4096)


def decodes_a_frame(data: bytes) -> bool:
    """Whether FFmpeg reads ``data`` as an MP4 and decodes a video frame from it: a header alone
    may front anything (an HTML page after an ``ftyp`` box)."""
    import av  # deferred: only uploads need FFmpeg

    try:
        with av.open(io.BytesIO(data), format="mp4") as container:
            if not container.streams.video:
                return False
            return next(container.decode(video=0), None) is not None
    except (av.FFmpegError, ValueError, EOFError):
        return False


def video_problem(video: bytes) -> str | None:
    """Why an upload is no sample video or anchor, or None: empty, too large, or no playable MP4."""
    if not video:
        return "choose a video file to upload"
    if len(video) > MAX_SAMPLE_BYTES:
        return f"the video is {len(video) / 1e6:.1f} MB; at most {MAX_SAMPLE_BYTES // (1024 * 1024)} MB"
    if not is_mp4(video) or not decodes_a_frame(video):
        return "the file is not an MP4 video (H.264 in an .mp4 file plays in every browser)"
    return None
