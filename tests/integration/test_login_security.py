"""Sessions and the login limit against real web processes (`python -m app serve`, as deployed):
an old cookie replayed after logout, X-Forwarded-For spoofing, concurrent guesses, the real
researcher logging in elsewhere while an attacker is limited, and two processes sharing one limit."""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition, dump_conditions
from app.models import Experiment
from app.settings import Settings
from tests.app.conftest import csrf_from
from tests.conftest import free_port
from tests.integration.processes import RESEARCHER_PASSWORD, Process, _env

pytestmark = pytest.mark.slow

LIMIT = Settings().login_max_failures
ATTACKER, RESEARCHER = "203.0.113.9", "198.51.100.20"


class Web:
    """`python -m app serve` on a loopback port (uvicorn started with the app's own proxy flags)."""

    def __init__(self, settings: Settings, log_dir: Path, env: dict[str, str] | None = None) -> None:
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        extra = {"HOST": "127.0.0.1", "PORT": str(self.port), **(env or {})}
        self.process = Process(
            f"web:{self.port}", [sys.executable, "-m", "app", "serve"],
            _env(settings.database_url, settings.data_dir, extra), log_dir / f"web-{self.port}.log",
        )  # fmt: skip
        deadline = time.monotonic() + 90
        while True:
            if not self.process.alive():
                raise RuntimeError(f"the web app exited:\n{self.process.output()}")
            try:
                if httpx.get(f"{self.base_url}/openapi.json", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"the web app did not start:\n{self.process.output()}")
            time.sleep(0.1)

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.base_url, timeout=60, follow_redirects=False)


@pytest.fixture
def start_web(settings: Settings, tmp_path: Path) -> Iterator[Callable[..., Web]]:
    started: list[Web] = []

    def start(env: dict[str, str] | None = None) -> Web:
        started.append(Web(settings, tmp_path, env))
        return started[-1]

    yield start
    for web in started:
        web.process.cleanup()


def login_form(client: httpx.Client) -> str:
    """Open the login page (an anonymous session); its CSRF token."""
    return csrf_from(client.get("/login"))  # type: ignore[arg-type]


def post_login(client: httpx.Client, token: str, password: str, *, forwarded_for: str | None = None) -> int:
    headers = {"x-forwarded-for": forwarded_for} if forwarded_for else {}
    response = client.post(
        "/login", data={"csrf_token": token, "username": "researcher", "password": password, "next": "/"},
        headers=headers,
    )  # fmt: skip
    return response.status_code


@pytest.fixture
def experiment_id(session_factory: sessionmaker[Session]) -> int:
    condition = RatingCondition(n_classes=2, class_labels=("bad", "good"))
    with session_factory() as session:
        experiment = Experiment(
            name="replay", env_id="HalfCheetah-v5", env_kwargs={}, conditions=dump_conditions([condition]),
            flow="open", total_steps=1000,
        )  # fmt: skip
        session.add(experiment)
        session.commit()
        return experiment.id


def test_an_old_cookie_replayed_after_logout_opens_nothing(start_web: Callable[..., Web], experiment_id: int) -> None:
    web = start_web()
    export = f"/experiments/{experiment_id}/export/labels.csv"
    with web.client() as browser:
        assert post_login(browser, login_form(browser), RESEARCHER_PASSWORD) == 303
        cookie = browser.cookies["rbrl_session"]
        assert browser.get("/api/researcher/experiments").status_code == 200
        assert browser.get(export).status_code == 200
        token = csrf_from(browser.get("/"))  # type: ignore[arg-type]
        assert browser.post("/logout", data={"csrf_token": token}).status_code == 303
    with web.client() as attacker:  # someone who copied the cookie before the logout
        attacker.cookies.set("rbrl_session", cookie)
        assert attacker.get("/api/researcher/experiments").status_code == 401
        # A download answers 401 whatever it accepts; a page sends the browser to the login.
        assert attacker.get(export, headers={"accept": "application/json"}).status_code == 401
        assert attacker.get(export).status_code == 401
        page = attacker.get("/")
        assert page.status_code == 303 and page.headers["location"].startswith("/login")


def test_spoofed_forwarded_for_headers_do_not_reset_the_limit(start_web: Callable[..., Web]) -> None:
    web = start_web()  # no TRUSTED_PROXIES: nobody's X-Forwarded-For is believed
    with web.client() as client:
        token = login_form(client)
        codes = [post_login(client, token, "guess", forwarded_for=f"198.18.0.{i}") for i in range(20)]
        assert codes == [401] * LIMIT + [429] * (20 - LIMIT)
        assert post_login(client, token, RESEARCHER_PASSWORD, forwarded_for="198.18.1.1") == 429


def test_fifty_concurrent_wrong_passwords_get_no_more_than_the_limit(start_web: Callable[..., Web]) -> None:
    web = start_web()
    clients = [web.client() for _ in range(50)]
    tokens = [login_form(client) for client in clients]  # 50 login forms, as 50 tabs would hold
    barrier = threading.Barrier(50)
    codes: list[int] = []
    lock = threading.Lock()

    def guess(client: httpx.Client, token: str) -> None:
        barrier.wait()
        code = post_login(client, token, "guess")
        with lock:
            codes.append(code)

    threads = [threading.Thread(target=guess, args=pair) for pair in zip(clients, tokens)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    for client in clients:
        client.close()
    assert len(codes) == 50
    assert Counter(codes) == {401: LIMIT, 429: 50 - LIMIT}


def test_the_researcher_logs_in_from_elsewhere_while_an_attacker_is_limited(start_web: Callable[..., Web]) -> None:
    # Behind a proxy (here the test itself, on 127.0.0.1), addresses come from X-Forwarded-For.
    web = start_web({"TRUSTED_PROXIES": "127.0.0.1"})
    with web.client() as attacker, web.client() as researcher:
        token = login_form(attacker)
        codes = [post_login(attacker, token, "guess", forwarded_for=ATTACKER) for _ in range(LIMIT + 3)]
        assert codes == [401] * LIMIT + [429] * 3
        # What the attacker writes in the header is kept left of what the proxy appends: no escape.
        assert post_login(attacker, token, "guess", forwarded_for=f"{RESEARCHER}, {ATTACKER}") == 429
        # The researcher's right password, from their own address, works at once.
        assert post_login(researcher, login_form(researcher), RESEARCHER_PASSWORD, forwarded_for=RESEARCHER) == 303
        assert researcher.get("/").status_code == 200


def test_two_web_processes_share_one_limit(start_web: Callable[..., Web]) -> None:
    first, second = start_web(), start_web()
    with first.client() as a, second.client() as b:
        tokens = {a: login_form(a), b: login_form(b)}
        codes = [post_login(client, tokens[client], "guess") for client in [a, b] * 4]
        assert codes == [401] * LIMIT + [429] * (8 - LIMIT)
