"""The login limit: failed logins counted in the database, so it holds across web processes.

Three counters apply to each attempt, one row each in ``login_throttle``:

- one account from one address (``login_max_failures``): stops a guesser at one address;
- one address, any accounts (``login_address_max_failures``): stops one address trying many names;
- one account, any addresses (``login_account_max_failures``): stops many addresses guessing one
  account. While it blocks, an address that logged in to that account before still may try,
  so a crowd of attackers cannot lock the researcher out of their usual place.

An attempt is counted *before* the slow password check, as a failure, in one transaction that
holds the counters' rows (PostgreSQL row locks; SQLite's single writer): however many attempts
arrive at once, no more than the limit get to the password check. A correct password then takes
its own count back (and clears the back-off of its account-and-address counter). The attempt
that reaches a limit starts a block of one window; each further block in a row doubles, up to
``login_max_block_s``; a counter forgets its blocks once it has been quiet that long.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timedelta

from sqlalchemy import delete, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from app.accounts.service import find_account, is_known_address
from app.accounts.passwords import verify_or_waste
from app.models import LoginThrottle, ResearcherAccount
from app.settings import Settings

# Counters untouched this long (and not blocking) are deleted, so guessed names do not pile up.
FORGET_AFTER = timedelta(days=1)


@dataclass(frozen=True)
class LoginLimits:
    max_failures: int
    address_max_failures: int
    account_max_failures: int
    window: timedelta
    max_block: timedelta

    @classmethod
    def from_settings(cls, settings: Settings) -> LoginLimits:
        return cls(
            max_failures=settings.login_max_failures,
            address_max_failures=settings.login_address_max_failures,
            account_max_failures=settings.login_account_max_failures,
            window=timedelta(seconds=settings.login_window_s),
            max_block=timedelta(seconds=settings.login_max_block_s),
        )


def normal_username(username: str) -> str:
    return username.strip().lower()[:100]


@dataclass(frozen=True)
class Keys:
    pair: str
    address: str
    account: str

    @classmethod
    def of(cls, *, username: str, address: str) -> Keys:
        name, addr = normal_username(username), address[:100]
        return cls(pair=f"pair:{len(addr)}:{addr}:{name}", address=f"addr:{addr}", account=f"acct:{name}")

    def all(self) -> list[str]:
        return sorted((self.pair, self.address, self.account))  # one lock order for every attempt


@dataclass
class Attempt:
    """One counted attempt; ``retry_after_s`` is set instead when it was refused (not counted)."""

    keys: Keys
    retry_after_s: float | None = None
    newly_blocked: set[str] = field(default_factory=set)

    @property
    def refused(self) -> bool:
        return self.retry_after_s is not None


def _limit(limits: LoginLimits, keys: Keys, key: str) -> int:
    if key == keys.pair:
        return limits.max_failures
    if key == keys.address:
        return limits.address_max_failures
    return limits.account_max_failures


def _lock_rows(session: Session, keys: list[str], now: datetime) -> dict[str, LoginThrottle]:
    """The counters' rows, made if missing, locked until the transaction ends.

    The insert comes first: on SQLite it takes the write lock (waiting its turn by the busy
    timeout), so no other process can count between this read and this write.
    """
    dialect = session.get_bind().dialect.name
    insert = postgresql.insert if dialect == "postgresql" else sqlite.insert
    session.execute(
        insert(LoginThrottle)
        .values([
            {"key": k, "failures": 0, "window_started_at": now, "strikes": 0, "updated_at": now} for k in keys
        ])
        .on_conflict_do_nothing(index_elements=["key"])
    )  # fmt: skip
    rows = session.scalars(
        select(LoginThrottle)
        .where(LoginThrottle.key.in_(keys))
        .order_by(LoginThrottle.key)
        .with_for_update()
        .execution_options(populate_existing=True)
    ).all()
    return {row.key: row for row in rows}


def begin_attempt(session: Session, *, username: str, address: str, limits: LoginLimits, now: datetime) -> Attempt:
    """Count a login attempt as failed until it proves otherwise, or refuse it (commits).

    The session must have no transaction open (this one is short and holds the counters).
    """
    keys = Keys.of(username=username, address=address)
    attempt = Attempt(keys)
    try:
        rows = _lock_rows(session, keys.all(), now)
        session.execute(
            delete(LoginThrottle).where(
                LoginThrottle.updated_at < now - FORGET_AFTER,
                (LoginThrottle.blocked_until.is_(None)) | (LoginThrottle.blocked_until < now),
            )
        )
        wait = timedelta(0)
        for key, row in rows.items():
            if row.blocked_until is not None and now - row.blocked_until >= limits.max_block:
                row.blocked_until, row.strikes = None, 0  # quiet long enough: the back-off starts over
            if now - row.window_started_at >= limits.window:
                row.failures, row.window_started_at = 0, now
            if row.blocked_until is not None and row.blocked_until > now:
                if key == keys.account and is_known_address(
                    session, username=normal_username(username), address=address, now=now
                ):
                    continue
                wait = max(wait, row.blocked_until - now)
        if wait > timedelta(0):
            attempt.retry_after_s = wait.total_seconds()
            session.commit()
            return attempt
        for key, row in rows.items():
            row.failures += 1
            row.updated_at = now
            if row.failures >= _limit(limits, keys, key):
                row.blocked_until = now + min(limits.max_block, limits.window * 2**min(row.strikes, 30))
                row.strikes += 1
                row.failures, row.window_started_at = 0, now
                attempt.newly_blocked.add(key)
        session.commit()
    except BaseException:
        session.rollback()
        raise
    return attempt


def attempt_succeeded(session: Session, *, attempt: Attempt, now: datetime) -> None:
    """The password was right: take this attempt's count back (commits).

    The account-and-address counter starts over (that pair has proved itself); the others lose
    this one count, and a block this attempt started is lifted.
    """
    keys = attempt.keys
    try:
        rows = _lock_rows(session, keys.all(), now)
        for key, row in rows.items():
            row.updated_at = now
            if key == keys.pair:
                row.failures, row.strikes, row.blocked_until = 0, 0, None
                continue
            row.failures = max(0, row.failures - 1)
            if key in attempt.newly_blocked:
                row.blocked_until, row.strikes = None, max(0, row.strikes - 1)
        session.commit()
    except BaseException:
        session.rollback()
        raise


@dataclass(frozen=True)
class LoginOutcome:
    """What a login attempt came to: the account (right password), or why not."""

    account: ResearcherAccount | None = None
    retry_after_s: float | None = None  # refused by the limit before the password was checked
    disabled: bool = False  # the right password for a disabled account


def authenticate(
    session: Session, *, username: str, password: str, address: str, limits: LoginLimits, now: datetime
) -> LoginOutcome:
    """Check a login under the limit (commits): counted first, then the password (scrypt, with
    no transaction held), then the count taken back if it was right."""
    attempt = begin_attempt(session, username=username, address=address, limits=limits, now=now)
    if attempt.refused:
        return LoginOutcome(retry_after_s=attempt.retry_after_s)
    account = find_account(session, username)
    stored = account.password_hash if account is not None else None
    session.rollback()  # end the read before the slow hash
    if not verify_or_waste(password, stored):
        return LoginOutcome()
    attempt_succeeded(session, attempt=attempt, now=now)
    assert account is not None
    if account.disabled_at is not None:
        return LoginOutcome(disabled=True)
    return LoginOutcome(account=account)
