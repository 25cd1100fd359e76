"""The upload checks (app.experiments.uploads): what passes as an MP4 video."""

from __future__ import annotations

from app.experiments import uploads
from trainer.rl.render import EncodedClip


def mp4_header_then_html(video: bytes) -> bytes:
    """A real MP4's first box (ftyp), then a web page: passes a header check, holds no video."""
    size = int.from_bytes(video[:4], "big")
    return video[:size] + b"<html><body><script>alert(document.cookie)</script></body></html>" * 20


def test_video_problem_decodes_a_frame(real_clip: EncodedClip) -> None:
    assert uploads.video_problem(real_clip.video) is None
    assert uploads.decodes_a_frame(real_clip.video)
    assert not uploads.decodes_a_frame(mp4_header_then_html(real_clip.video))
    assert "not an MP4 video" in (uploads.video_problem(mp4_header_then_html(real_clip.video)) or "")
    assert uploads.video_problem(b"") == "choose a video file to upload"


def test_is_mp4(real_clip: EncodedClip) -> None:
    assert uploads.is_mp4(real_clip.video)
    assert not uploads.is_mp4(b"\x1aE\xdf\xa3" + b"\0" * 60)  # WebM
    assert not uploads.is_mp4(real_clip.video[4:])
