"""Clip and sample videos: a participant's under their token, a researcher's behind the login.

GET /api/participant/{token}/clips/{ref}.mp4    a clip one of the participant's queries holds
GET /api/participant/{token}/samples/{id}.mp4   a sample video of the participant's experiment
GET /api/participant/{token}/anchors/{id}.mp4   a class anchor of the participant's experiment
GET /clips/{ref}.mp4                            any clip, for a logged-in researcher
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, Request, Response
from fastapi.responses import StreamingResponse
from sqlalchemy.exc import OperationalError, ProgrammingError
from sqlalchemy.orm import Session

from app.accounts import auth
from app.accounts.auth import ResearcherDep
from app.clips import service as clip_service
from app.deps import SessionDep
from app.participants.labelling import get_participant

router = APIRouter()


def _load_key(app: FastAPI) -> bytes:
    with app.state.session_factory() as session:
        secret = auth.ensure_secret(session, clip_service.CLIP_KEY_SECRET)
    key = app.state.clip_url_key = clip_service.url_key(secret)
    return key


def install(app: FastAPI) -> None:
    """Load (or make) the clip URL key at start-up, so no request, refused or not, writes it;
    if the database is not ready yet, the first request that needs it does. And give the
    researcher's templates clip_url(request, clip_id)."""
    app.state.templates.env.globals["clip_url"] = researcher_clip_url
    try:
        _load_key(app)
    except (OperationalError, ProgrammingError):
        app.state.clip_url_key = None


def clip_key(request: Request) -> bytes:
    """This server's clip URL key (read once per process from ServerSecret)."""
    key = getattr(request.app.state, "clip_url_key", None)
    return key if key is not None else _load_key(request.app)  # type: ignore[no-any-return]


ClipKeyDep = Annotated[bytes, Depends(clip_key)]


def researcher_clip_url(request: Request, clip_id: int) -> str:
    """For the researcher's pages (a template global): the URL of a clip."""
    return clip_service.researcher_clip_url(clip_key(request), clip_id)


def video_response(request: Request, video: clip_service.Video, *, cache_control: str) -> Response:
    """The video, or the byte range the request asks for, streamed from the database."""
    headers = {"Accept-Ranges": "bytes", "Cache-Control": cache_control}
    size = video.size
    try:
        byte_range = clip_service.parse_range(request.headers.get("range"), size)
    except clip_service.RangeNotSatisfiable:
        return Response(status_code=416, headers={**headers, "Content-Range": f"bytes */{size}"})
    status = 200
    start, end = 0, size - 1
    if byte_range is not None:
        status, start, end = 206, byte_range.start, byte_range.end
        headers["Content-Range"] = f"bytes {start}-{end}/{size}"
    headers["Content-Length"] = str(end - start + 1)
    chunks = clip_service.read_chunks(request.app.state.session_factory, video, start, end)
    return StreamingResponse(chunks, status_code=status, media_type=video.mime_type, headers=headers)


# A clip never changes once rendered; the URL is the participant's own, so only their browser keeps it.
_CLIP_CACHE = "private, max-age=86400, immutable"
_SAMPLE_CACHE = "private, max-age=3600"


def _streamed(request: Request, db: Session, video: clip_service.Video, cache_control: str) -> Response:
    db.close()  # nothing more to read with it: the body is read in chunks, each by its own session
    return video_response(request, video, cache_control=cache_control)


@router.get("/api/participant/{token}/clips/{ref}.mp4", response_class=Response)
def participant_clip(token: str, ref: str, request: Request, db: SessionDep, key: ClipKeyDep) -> Response:
    participant = get_participant(db, token=token)
    clip_id = clip_service.clip_id_of(key, ref)
    return _streamed(request, db, clip_service.clip_for_participant(db, participant=participant, clip_id=clip_id),
                     _CLIP_CACHE)  # fmt: skip


@router.get("/clips/{ref}.mp4", response_class=Response, include_in_schema=False)
def researcher_clip(ref: str, request: Request, db: SessionDep, researcher: ResearcherDep, key: ClipKeyDep) -> Response:
    return _streamed(request, db, clip_service.clip_for_researcher(db, clip_id=clip_service.clip_id_of(key, ref)),
                     _CLIP_CACHE)  # fmt: skip


ExperimentVideo = Callable[[Session, int, int], clip_service.Video]
"""An experiment's video by its id (the experiment's id, then the video's), else NotFound."""


def _experiment_video_routes(kind: str, load: ExperimentVideo, description: str) -> None:
    """GET a video of an experiment's `kind` (samples, anchors): its participants' under their
    token, its researchers' behind the login; the same lookup and headers for both."""

    def for_participant(token: str, video_id: int, request: Request, db: SessionDep) -> Response:
        experiment_id = get_participant(db, token=token).experiment_id
        return _streamed(request, db, load(db, experiment_id, video_id), _SAMPLE_CACHE)

    def for_researcher(
        experiment_id: int, video_id: int, request: Request, db: SessionDep, researcher: ResearcherDep
    ) -> Response:
        return _streamed(request, db, load(db, experiment_id, video_id), _SAMPLE_CACHE)

    router.add_api_route(f"/api/participant/{{token}}/{kind}/{{video_id}}.mp4", for_participant, methods=["GET"],
                         response_class=Response, name=f"participant_{kind}", description=description)  # fmt: skip
    router.add_api_route(f"/experiments/{{experiment_id}}/{kind}/{{video_id}}.mp4", for_researcher, methods=["GET"],
                         response_class=Response, name=f"researcher_{kind}", include_in_schema=False)  # fmt: skip


_experiment_video_routes(
    "samples", lambda db, experiment_id, video_id: clip_service.sample_for_experiment(
        db, experiment_id=experiment_id, sample_id=video_id),
    "A sample video of the participant's experiment.",
)  # fmt: skip
_experiment_video_routes(
    "anchors", lambda db, experiment_id, video_id: clip_service.anchor_for_experiment(
        db, experiment_id=experiment_id, anchor_id=video_id),
    "An example clip of a rating class (app.raters.anchors) of the participant's experiment.",
)  # fmt: skip
