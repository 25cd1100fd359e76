"""GET /clips/{id}.mp4"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from app.deps import SessionDep
from app.services import clips as clip_service

router = APIRouter()


@router.get("/clips/{clip_id}.mp4", response_class=Response)
def get_clip_video(clip_id: int, request: Request, db: SessionDep) -> Response:
    clip = clip_service.get_clip(db, clip_id=clip_id)
    size = len(clip.video)
    headers = {
        "Accept-Ranges": "bytes",
        # A clip never changes once rendered.
        "Cache-Control": "private, max-age=86400, immutable",
    }
    try:
        byte_range = clip_service.parse_range(request.headers.get("range"), size)
    except clip_service.RangeNotSatisfiable:
        return Response(status_code=416, headers={**headers, "Content-Range": f"bytes */{size}"})
    if byte_range is None:
        return Response(content=clip.video, media_type=clip.mime_type, headers=headers)
    body = clip.video[byte_range.start : byte_range.end + 1]
    headers["Content-Range"] = f"bytes {byte_range.start}-{byte_range.end}/{size}"
    return Response(content=body, status_code=206, media_type=clip.mime_type, headers=headers)
