"""Errors raised by service functions, and the machine-readable codes every error body carries.

Every JSON error the app answers is ``{"detail": <message for people>, "code": <ErrorCode>}``
(app.main installs the handlers); programs, the participant's pages among them, branch on
``code`` only: the message may be reworded at any time, the codes are part of the API and
listed in docs/api.md, "Error codes".
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from enum import StrEnum
from typing import Any, ParamSpec, TypeVar

from sqlalchemy.orm import Session


class ErrorCode(StrEnum):
    """Every ``code`` an error body can carry. Adding one means documenting it in docs/api.md."""

    # Generic: the default of each error class, and the framework's own errors.
    bad_request = "bad_request"
    not_found = "not_found"
    conflict = "conflict"
    validation_error = "validation_error"  # a body or parameter the API cannot take (FastAPI's 422 too)
    out_of_range = "out_of_range"  # a number beyond what the database stores
    method_not_allowed = "method_not_allowed"
    body_too_large = "body_too_large"
    database_unavailable = "database_unavailable"  # 503: retry after Retry-After
    internal_error = "internal_error"
    extra_not_installed = "extra_not_installed"  # 501: pip install an optional extra, e.g. rbrl-studio[datasets]
    http_error = "http_error"  # any other framework status
    # The researcher's login.
    login_required = "login_required"
    csrf_failed = "csrf_failed"
    # The participant's study.
    participant_not_found = "participant_not_found"  # no participant has this link token
    study_closed = "study_closed"  # 410: the experiment is archived
    stage_mismatch = "stage_mismatch"  # the request names a stage the participant is not in (another tab moved on)
    consent_required = "consent_required"
    questionnaire_required = "questionnaire_required"  # leave a questionnaire by submitting it
    invalid_answers = "invalid_answers"  # questionnaire answers refused; `fields` says which and why
    condition_running = "condition_running"  # a timed condition cannot be left before its time is up
    break_not_over = "break_not_over"
    untimed_condition = "untimed_condition"  # an open-flow condition has no next stage
    last_stage = "last_stage"
    study_complete = "study_complete"
    left_study = "left_study"  # declined consent or turned away: the page shows the last page, with its code
    decline_not_offered = "decline_not_offered"  # added by hand, not through an enrolment link: no decline, no code
    # Labelling.
    query_not_found = "query_not_found"
    label_not_found = "label_not_found"  # no label with this client id (e.g. it was never stored)
    no_labelling_stage = "no_labelling_stage"  # the participant is not in practice or a condition
    condition_not_started = "condition_not_started"
    practice_finished = "practice_finished"
    time_up = "time_up"
    query_not_served = "query_not_served"  # the query was not served to this participant
    query_other_condition = "query_other_condition"
    query_answered = "query_answered"
    label_id_reused = "label_id_reused"  # a label id replayed with a different answer
    nothing_to_undo = "nothing_to_undo"
    not_last_label = "not_last_label"  # only the last label can be undone
    # Answers to one questionnaire item, in an invalid_answers error's `fields`.
    answer_required = "answer_required"
    answer_invalid = "answer_invalid"


class ServiceError(Exception):
    status_code = 400
    code = ErrorCode.bad_request

    def __init__(
        self, message: str, *, code: ErrorCode | None = None, fields: dict[str, dict[str, str]] | None = None
    ) -> None:
        super().__init__(message)
        self.message = message
        self.code = code or type(self).code
        # Per-field problems, {name: {"code": ..., "message": ...}}, for a form to mark each one.
        self.fields = fields

    def body(self) -> dict[str, Any]:
        return error_body(self.message, self.code, fields=self.fields)


class NotFound(ServiceError):
    status_code = 404
    code = ErrorCode.not_found


class Conflict(ServiceError):
    status_code = 409
    code = ErrorCode.conflict


class Invalid(ServiceError):
    status_code = 422
    code = ErrorCode.validation_error


class Gone(ServiceError):
    status_code = 410
    code = ErrorCode.study_closed


def error_body(detail: Any, code: ErrorCode, *, fields: dict[str, dict[str, str]] | None = None) -> dict[str, Any]:
    """The JSON body of every error response."""
    body: dict[str, Any] = {"detail": detail, "code": code.value}
    if fields:
        body["fields"] = fields
    return body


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
