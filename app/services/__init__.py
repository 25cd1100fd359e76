"""Plain service functions: the web routes stay thin over these."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, ParamSpec, TypeVar

from sqlalchemy.orm import Session

from app.errors import ServiceError

P = ParamSpec("P")
R = TypeVar("R")


def nothing_on_refusal(service: Callable[P, R]) -> Callable[P, R]:
    """A service function (session first) whose refusal changes nothing: on a ServiceError the
    session is rolled back before the error goes on, so whatever the function had added or
    changed before it found the problem is gone, and the page that shows the error reads the
    database as it was."""

    @functools.wraps(service)
    def refusing(*args: P.args, **kwargs: P.kwargs) -> R:
        session: Any = args[0] if args else None
        try:
            return service(*args, **kwargs)
        except ServiceError:
            if isinstance(session, Session):
                session.rollback()
            raise

    return refusing
