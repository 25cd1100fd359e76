"""The login limit's counters (app.accounts.login_limit), on both database engines, with the
clock given. Through real server processes: tests/integration/test_login_security.py."""

from __future__ import annotations

import threading
from datetime import timedelta

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.accounts import service as accounts
from app.accounts.login_limit import FORGET_AFTER, LoginLimits, attempt_succeeded, authenticate, begin_attempt
from app.models import LoginThrottle, utcnow
from tests.app.conftest import PASSWORD, set_test_password

LIMITS = LoginLimits(
    max_failures=5, address_max_failures=8, account_max_failures=12,
    window=timedelta(seconds=60), max_block=timedelta(seconds=600),
)  # fmt: skip
ATTACKER, RESEARCHER = "203.0.113.9", "198.51.100.20"


def fail(session: Session, n: int, *, address: str = ATTACKER, username: str = "researcher", now=None) -> list[bool]:  # type: ignore[no-untyped-def]
    """Make n wrong attempts; whether each was let through to the password check."""
    now = now or utcnow()
    return [not begin_attempt(session, username=username, address=address, limits=LIMITS, now=now).refused for _ in range(n)]


def test_the_limit_is_per_account_and_address(session_factory: sessionmaker[Session]) -> None:
    now = utcnow()
    with session_factory() as session:
        assert fail(session, 6, now=now) == [True] * 5 + [False]
        refused = begin_attempt(session, username="researcher", address=ATTACKER, limits=LIMITS, now=now)
        assert refused.retry_after_s == pytest.approx(60)
        # The researcher elsewhere is not locked out; nor is the attacker's address for another name.
        assert fail(session, 1, address=RESEARCHER, now=now) == [True]
        assert fail(session, 1, username="ada", now=now) == [True]
        # Case and spaces do not make another account's counter.
        assert fail(session, 1, username=" Researcher ", now=now) == [False]


def test_the_back_off_doubles_and_is_forgotten_after_a_quiet_spell(session_factory: sessionmaker[Session]) -> None:
    start = utcnow()
    with session_factory() as session:
        assert fail(session, 5, now=start) == [True] * 5
        assert fail(session, 1, now=start + timedelta(seconds=59)) == [False]
        later = start + timedelta(seconds=60)  # the first block (one window) is over
        assert fail(session, 5, now=later) == [True] * 5
        assert begin_attempt(session, username="researcher", address=ATTACKER, limits=LIMITS, now=later).retry_after_s == (
            pytest.approx(120)
        )
        assert fail(session, 1, now=later + timedelta(seconds=119)) == [False]
        assert fail(session, 5, now=later + timedelta(seconds=120)) == [True] * 5  # third block: 240 s
        assert fail(session, 1, now=later + timedelta(seconds=120 + 239)) == [False]
        quiet = later + timedelta(seconds=120) + timedelta(seconds=240) + LIMITS.max_block
        assert fail(session, 5, now=quiet) == [True] * 5
        assert begin_attempt(session, username="researcher", address=ATTACKER, limits=LIMITS, now=quiet).retry_after_s == (
            pytest.approx(60)
        )


def test_one_address_trying_many_names_is_limited(session_factory: sessionmaker[Session]) -> None:
    now = utcnow()
    with session_factory() as session:
        allowed = [fail(session, 1, username=f"name{i}", now=now)[0] for i in range(10)]
        assert allowed == [True] * 8 + [False] * 2
        assert fail(session, 1, username="researcher", address=RESEARCHER, now=now) == [True]


def test_many_addresses_guessing_one_account_spare_an_address_that_logged_in_before(
    session_factory: sessionmaker[Session],
) -> None:
    set_test_password(session_factory)
    now = utcnow()
    with session_factory() as session:
        account = accounts.get_account(session, "researcher")
        accounts.open_session(session, account=account, address=RESEARCHER, now=now - timedelta(days=2))
        allowed = [fail(session, 1, address=f"203.0.113.{i}", now=now)[0] for i in range(14)]
        assert allowed == [True] * 12 + [False] * 2  # a crowd of addresses, one account
        assert fail(session, 1, address="192.0.2.77", now=now) == [False]  # a new address waits too
        outcome = authenticate(
            session, username="researcher", password=PASSWORD, address=RESEARCHER, limits=LIMITS, now=now
        )
        assert outcome.account is not None and outcome.account.username == "researcher"


def test_a_right_password_takes_its_count_back(session_factory: sessionmaker[Session]) -> None:
    set_test_password(session_factory)
    now = utcnow()
    with session_factory() as session:
        assert fail(session, 4, address=RESEARCHER, now=now) == [True] * 4
        attempt = begin_attempt(session, username="researcher", address=RESEARCHER, limits=LIMITS, now=now)
        assert not attempt.refused and attempt.newly_blocked  # the fifth starts a block ...
        attempt_succeeded(session, attempt=attempt, now=now)  # ... which the right password lifts
        # The address's count: 4 + 4 reaches its limit of 8 (the right one was taken back).
        assert fail(session, 5, address=RESEARCHER, now=now) == [True] * 4 + [False]
        wrong = authenticate(session, username="researcher", password="no", address=ATTACKER, limits=LIMITS, now=now)
        right = authenticate(session, username="researcher", password=PASSWORD, address=ATTACKER, limits=LIMITS, now=now)
        assert wrong.account is None and right.account is not None


def test_an_unknown_name_counts_like_a_wrong_password(session_factory: sessionmaker[Session]) -> None:
    now = utcnow()
    with session_factory() as session:
        for _ in range(5):
            outcome = authenticate(session, username="nobody", password="x", address=ATTACKER, limits=LIMITS, now=now)
            assert outcome.account is None and outcome.retry_after_s is None
        assert authenticate(
            session, username="nobody", password="x", address=ATTACKER, limits=LIMITS, now=now
        ).retry_after_s == pytest.approx(60)


def test_idle_counters_are_forgotten(session_factory: sessionmaker[Session]) -> None:
    start = utcnow()
    with session_factory() as session:
        fail(session, 1, username="typo", now=start)
        assert session.scalar(select(LoginThrottle).where(LoginThrottle.key == "acct:typo")) is not None
        fail(session, 1, username="researcher", address=RESEARCHER, now=start + FORGET_AFTER + timedelta(seconds=1))
        session.expire_all()
        assert session.scalar(select(LoginThrottle).where(LoginThrottle.key == "acct:typo")) is None


def test_concurrent_attempts_never_get_more_than_the_limit_through(session_factory: sessionmaker[Session]) -> None:
    """50 attempts at once (threads, each with its own connection): exactly the limit counted."""
    now = utcnow()
    results: list[bool] = []
    lock = threading.Lock()
    barrier = threading.Barrier(50)

    def one() -> None:
        with session_factory() as session:
            barrier.wait()
            attempt = begin_attempt(session, username="researcher", address=ATTACKER, limits=LIMITS, now=now)
            with lock:
                results.append(not attempt.refused)

    threads = [threading.Thread(target=one) for _ in range(50)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert len(results) == 50
    assert sum(results) == LIMITS.max_failures
