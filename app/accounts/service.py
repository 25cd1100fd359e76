"""Named researcher accounts, their sessions, and the export log.

Each researcher has an account (username, scrypt password hash) and any number of sessions.
A session is a row in ``researcher_session``; the cookie carries a random id whose SHA-256 is
the row's ``token_hash``. A session ends on logout, on "log out everywhere", when the account's
password changes or the account is disabled, after ``session_idle_minutes`` without a request,
and ``session_max_hours`` after login. An ended session is kept (with why it ended), never
reopened. The command line (``python -m app researchers ...``) and the login routes use these.
"""

from __future__ import annotations

import hashlib
import re
import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from app.accounts.passwords import hash_password
from app.errors import Conflict, Invalid, NotFound
from app.models import ExportRecord, ResearcherAccount, ResearcherSession
from app.settings import Settings

DEFAULT_USERNAME = "researcher"  # the account RESEARCHER_PASSWORD sets
USERNAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._@-]{0,99}")
MIN_PASSWORD_LENGTH = 8
# A session's last request is written at most this often (a write per page view is wasted work).
TOUCH_EVERY = timedelta(seconds=60)
# An address that logged in to an account this recently is "known" to the login limit.
KNOWN_ADDRESS_FOR = timedelta(days=30)


@dataclass(frozen=True)
class SessionPolicy:
    idle: timedelta
    absolute: timedelta

    @classmethod
    def from_settings(cls, settings: Settings) -> SessionPolicy:
        return cls(idle=timedelta(minutes=settings.session_idle_minutes), absolute=timedelta(hours=settings.session_max_hours))


# --- accounts -------------------------------------------------------------------------------


def check_username(username: str) -> str:
    if not USERNAME_PATTERN.fullmatch(username):
        raise Invalid(
            f"invalid username {username[:100]!r}: 1 to 100 letters, digits and . _ @ -, starting with a letter or digit"
        )
    return username


def check_password(password: str) -> str:
    if len(password) < MIN_PASSWORD_LENGTH:
        raise Invalid(f"the password must have at least {MIN_PASSWORD_LENGTH} characters")
    if "\x00" in password:
        raise Invalid("the password must not hold a NUL character")
    return password


def find_account(session: Session, username: str) -> ResearcherAccount | None:
    return session.scalar(select(ResearcherAccount).where(ResearcherAccount.username == username))


def get_account(session: Session, username: str) -> ResearcherAccount:
    account = find_account(session, username)
    if account is None:
        raise NotFound(f"no researcher account named {username[:100]!r}")
    return account


def create_account(session: Session, *, username: str, password: str) -> ResearcherAccount:
    """A new account (commits); Invalid for a bad name or short password, Conflict if taken."""
    check_username(username)
    check_password(password)
    if find_account(session, username) is not None:
        raise Conflict(f"a researcher account named {username!r} already exists")
    account = ResearcherAccount(username=username, password_hash=hash_password(password))
    session.add(account)
    session.commit()
    return account


def change_password(session: Session, *, account: ResearcherAccount, password: str, now: datetime) -> int:
    """A new password (commits); every session of the account ends. Returns how many ended.

    The password is not checked for length here: RESEARCHER_PASSWORD sets whatever it is given,
    as it always has; the command line checks first (``check_password``).
    """
    account.password_hash = hash_password(password)
    ended = _end_where(session, ResearcherSession.account_id == account.id, reason="password", now=now)
    session.commit()
    return ended


def set_disabled(session: Session, *, account: ResearcherAccount, disabled: bool, now: datetime) -> int:
    """Disable an account (it cannot log in; its sessions end) or enable it again (commits)."""
    ended = 0
    if disabled:
        if account.disabled_at is None:
            account.disabled_at = now
        ended = _end_where(session, ResearcherSession.account_id == account.id, reason="disabled", now=now)
    else:
        account.disabled_at = None
    session.commit()
    return ended


@dataclass(frozen=True)
class AccountRow:
    username: str
    created_at: datetime
    disabled_at: datetime | None
    live_sessions: int
    last_seen_at: datetime | None


def account_rows(session: Session, *, policy: SessionPolicy, now: datetime) -> list[AccountRow]:
    """Every account with its live sessions and its last request, by name."""
    live = (
        select(ResearcherSession.account_id, func.count().label("n"), func.max(ResearcherSession.last_seen_at).label("seen"))
        .where(_live(policy, now))
        .group_by(ResearcherSession.account_id)
        .subquery()
    )
    rows = session.execute(
        select(ResearcherAccount, live.c.n, live.c.seen)
        .outerjoin(live, live.c.account_id == ResearcherAccount.id)
        .order_by(ResearcherAccount.username)
    ).all()
    return [AccountRow(a.username, a.created_at, a.disabled_at, int(n or 0), seen) for a, n, seen in rows]


# --- sessions -------------------------------------------------------------------------------


def hash_token(raw: str) -> str:
    return hashlib.sha256(raw.encode("utf-8")).hexdigest()


def _live(policy: SessionPolicy, now: datetime):  # type: ignore[no-untyped-def]
    return (
        ResearcherSession.ended_at.is_(None)
        & (ResearcherSession.created_at > now - policy.absolute)
        & (ResearcherSession.last_seen_at > now - policy.idle)
    )


def open_session(session: Session, *, account: ResearcherAccount, address: str, now: datetime) -> str:
    """A new session for ``account`` (commits); returns the raw id for the cookie."""
    raw = secrets.token_urlsafe(32)
    session.add(
        ResearcherSession(
            token_hash=hash_token(raw), account_id=account.id, address=address[:100], created_at=now, last_seen_at=now
        )
    )
    session.commit()
    return raw


def live_session(session: Session, *, raw: str, policy: SessionPolicy, now: datetime) -> ResearcherSession | None:
    """The live session with this raw id, its account enabled; None if it ended or timed out.

    Its last request time moves on (at most once a minute, committed at once), for the idle
    time-out.
    """
    row = session.scalar(
        select(ResearcherSession).where(ResearcherSession.token_hash == hash_token(raw), _live(policy, now))
    )
    if row is None or row.account.disabled_at is not None:
        return None
    if now - row.last_seen_at >= TOUCH_EVERY:
        session.execute(
            update(ResearcherSession)
            .where(ResearcherSession.id == row.id, ResearcherSession.ended_at.is_(None))
            .values(last_seen_at=now)
        )
        session.commit()
        row.last_seen_at = now
    return row


def _end_where(session: Session, where: object, *, reason: str, now: datetime) -> int:
    result = session.execute(
        update(ResearcherSession)
        .where(where, ResearcherSession.ended_at.is_(None))  # type: ignore[arg-type]
        .values(ended_at=now, end_reason=reason)
        .execution_options(synchronize_session=False)
    )
    return int(result.rowcount or 0)  # type: ignore[attr-defined]


def end_session(session: Session, *, raw: str, now: datetime) -> int:
    """End this one session (logout; commits). Safe to repeat."""
    ended = _end_where(session, ResearcherSession.token_hash == hash_token(raw), reason="logout", now=now)
    session.commit()
    return ended


def end_all_sessions(session: Session, *, account_id: int, now: datetime) -> int:
    """End every session of one account ("log out everywhere"; commits)."""
    ended = _end_where(session, ResearcherSession.account_id == account_id, reason="everywhere", now=now)
    session.commit()
    return ended


def is_known_address(session: Session, *, username: str, address: str, now: datetime) -> bool:
    """Whether ``address`` logged in to the account ``username`` within KNOWN_ADDRESS_FOR."""
    found = session.scalar(
        select(ResearcherSession.id)
        .join(ResearcherAccount, ResearcherAccount.id == ResearcherSession.account_id)
        .where(
            ResearcherAccount.username == username,
            ResearcherSession.address == address[:100],
            ResearcherSession.created_at > now - KNOWN_ADDRESS_FOR,
        )
        .limit(1)
    )
    return found is not None


# --- export log -----------------------------------------------------------------------------


def record_export(
    session: Session, *, experiment_id: int, researcher_id: int | None, what: str, now: datetime
) -> ExportRecord:
    """Note who exported what (commits)."""
    record = ExportRecord(experiment_id=experiment_id, researcher_id=researcher_id, what=what[:50], exported_at=now)
    session.add(record)
    session.commit()
    return record


def export_history(session: Session, *, experiment_id: int, limit: int = 100) -> list[ExportRecord]:
    """The experiment's exports, newest first, with who made them."""
    return list(
        session.scalars(
            select(ExportRecord)
            .where(ExportRecord.experiment_id == experiment_id)
            .order_by(ExportRecord.exported_at.desc(), ExportRecord.id.desc())
            .limit(limit)
        )
    )
