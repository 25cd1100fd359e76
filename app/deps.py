"""FastAPI dependencies: the database session."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session


def get_db(request: Request) -> Iterator[Session]:
    session: Session = request.app.state.session_factory()
    try:
        yield session
    finally:
        session.close()


def get_writer_db(request: Request) -> Iterator[Session]:
    """A session for a request that writes, taken in turn with the process's other writers.

    SQLite allows one writer at a time, and a writer that finds the database locked sleeps
    in growing steps (up to 100 ms) before it tries again; taking turns in the process
    instead keeps the label POST fast under many participants. A no-op on PostgreSQL.
    """
    with request.app.state.writer_lock:
        session: Session = request.app.state.session_factory()
        try:
            yield session
        finally:
            session.close()


SessionDep = Annotated[Session, Depends(get_db)]
WriterSessionDep = Annotated[Session, Depends(get_writer_db)]
