"""The participant client in process: a busy database is waited out and the call repeated, and a
label whose commit was lost is stored once (the client id is the same on every try)."""

from __future__ import annotations

import sqlite3

import pytest
from sqlalchemy import select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.models import Label
from research import participant_client
from research.participant_client import InProcessParticipant
from tests.conftest import Study


@pytest.mark.parametrize("lost", ["before", "after"], ids=["commit-refused", "commit-done-answer-lost"])
def test_a_label_through_a_busy_database_is_stored_once(
    study: Study, session_factory: sessionmaker[Session], monkeypatch: pytest.MonkeyPatch, lost: str
) -> None:
    monkeypatch.setattr(participant_client, "RETRY_BACKOFF_S", (0.0, 0.0))
    participant = InProcessParticipant(session_factory, study.token)
    query = participant.next()
    assert query is not None
    real_commit = Session.commit
    busy = [True]  # the first commit only

    def commit_once_busy(self: Session) -> None:
        if busy:
            busy.clear()
            if lost == "after":  # the label is in; only the answer to the commit is lost
                real_commit(self)
            else:
                self.rollback()
            raise OperationalError("COMMIT", {}, sqlite3.OperationalError("database is locked"))
        real_commit(self)

    monkeypatch.setattr(Session, "commit", commit_once_busy)
    result = participant.label(query, 2)

    assert result.stored and participant.stats.retries == 1
    assert result.created == (lost == "before")  # after a lost answer the retry is a replay
    with session_factory() as session:
        ratings = session.scalars(select(Label.rating).where(Label.query_id == query.query_id)).all()
    assert ratings == [2]


def test_a_database_busy_past_every_retry_is_an_error(
    study: Study, session_factory: sessionmaker[Session], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(participant_client, "RETRY_BACKOFF_S", (0.0, 0.0))
    participant = InProcessParticipant(session_factory, study.token)
    query = participant.next()
    assert query is not None

    def always_busy(self: Session) -> None:
        self.rollback()
        raise OperationalError("COMMIT", {}, sqlite3.OperationalError("database is locked"))

    monkeypatch.setattr(Session, "commit", always_busy)
    with pytest.raises(OperationalError):
        participant.label(query, 1)
    assert participant.stats.retries == 2
    monkeypatch.undo()
    with session_factory() as session:
        assert session.scalars(select(Label).where(Label.query_id == query.query_id)).all() == []
