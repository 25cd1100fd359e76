"""Named researcher accounts: `python -m app researchers ...`, each account's own password and
sessions, RESEARCHER_PASSWORD for the account `researcher`, and who created and exported what."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app import cli
from app.accounts.passwords import verify_password
from app.main import create_app
from app.models import Experiment, ExportRecord, ResearcherAccount
from app.settings import Settings
from tests.app.conftest import login, page_csrf
from tests.app.experiments.test_forms import create as create_experiment

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture
def env(settings: Settings, monkeypatch: pytest.MonkeyPatch) -> Settings:
    monkeypatch.setenv("DATABASE_URL", settings.database_url)
    return settings


def researchers(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, *args: str, stdin: str = "") -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "stdin", io.StringIO(stdin))
    code = cli.main(["researchers", *args])
    out, err = capsys.readouterr()
    return code, out, err


def account(session_factory: sessionmaker[Session], name: str) -> ResearcherAccount | None:
    with session_factory() as session:
        return session.scalar(select(ResearcherAccount).where(ResearcherAccount.username == name))


def test_add_list_disable_and_reset_from_the_shell(
    env: Settings, session_factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    code, out, _ = researchers(capsys, monkeypatch, "add", "ada", "--password-stdin", stdin="ada's password\n")
    assert code == 0 and "ada" in out
    stored = account(session_factory, "ada")
    assert stored is not None and verify_password("ada's password", stored.password_hash)

    code, out, _ = researchers(capsys, monkeypatch, "list", "--json")
    rows = json.loads(out)
    assert [r["username"] for r in rows] == ["ada"] and rows[0]["disabled_at"] is None

    code, _, err = researchers(capsys, monkeypatch, "reset-password", "ada", "--password-stdin", stdin="a new one!\n")
    assert code == 0
    stored = account(session_factory, "ada")
    assert stored is not None and verify_password("a new one!", stored.password_hash)

    assert researchers(capsys, monkeypatch, "disable", "ada")[0] == 0
    code, out, _ = researchers(capsys, monkeypatch, "list")
    header, row = (line.split("\t") for line in out.strip().splitlines())
    assert row[header.index("disabled_at")] != ""
    assert researchers(capsys, monkeypatch, "enable", "ada")[0] == 0
    assert account(session_factory, "ada").disabled_at is None  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("args", "stdin", "message"),
    [
        (("add", "ada", "--password-stdin"), "short\n", "at least 8 characters"),
        (("add", "no spaces", "--password-stdin"), "long enough\n", "invalid username"),
        (("add", "ada"), "", "no terminal"),  # stdin is not a terminal, and no --password-stdin
        (("disable", "nobody"), "", "no researcher account named 'nobody'"),
        (("reset-password", "nobody", "--password-stdin"), "long enough\n", "no researcher account"),
    ],
)
def test_bad_input_is_a_message_and_changes_nothing(
    env: Settings, session_factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch, args: tuple[str, ...], stdin: str, message: str,
) -> None:
    code, _, err = researchers(capsys, monkeypatch, *args, stdin=stdin)
    assert code == 2 and message in err
    with session_factory() as session:
        assert session.scalars(select(ResearcherAccount)).all() == []


def test_a_name_cannot_be_taken_twice(
    env: Settings, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    assert researchers(capsys, monkeypatch, "add", "ada", "--password-stdin", stdin="first password\n")[0] == 0
    code, _, err = researchers(capsys, monkeypatch, "add", "ada", "--password-stdin", stdin="second password\n")
    assert code == 2 and "already exists" in err


@pytest.mark.slow
def test_the_command_runs_as_python_m_app(env: Settings) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "app", "researchers", "add", "grace", "--password-stdin"],
        input="grace's password\n", capture_output=True, text=True, cwd=ROOT,
        env={"PATH": "/usr/bin:/bin", "DATABASE_URL": env.database_url, "MUJOCO_GL": "egl"},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr


def test_each_researcher_has_their_own_password_and_sessions(
    env: Settings, settings: Settings, session_factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    researchers(capsys, monkeypatch, "add", "ada", "--password-stdin", stdin="ada's password\n")
    researchers(capsys, monkeypatch, "add", "grace", "--password-stdin", stdin="grace's password\n")
    app = create_app(settings)
    try:
        with TestClient(app) as ada, TestClient(app) as grace:
            assert login(ada, "grace's password", username="ada").status_code == 401
            assert login(ada, "ada's password", username="ada").status_code == 303
            assert login(grace, "grace's password", username="grace").status_code == 303
            assert ">ada<" in ada.get("/").text and ">grace<" in grace.get("/").text
            # Grace's new password ends her sessions, not Ada's.
            researchers(capsys, monkeypatch, "reset-password", "grace", "--password-stdin", stdin="another one\n")
            assert grace.get("/", follow_redirects=False).status_code == 303
            assert ada.get("/", follow_redirects=False).status_code == 200
    finally:
        app.state.engine.dispose()


def test_researcher_password_sets_the_account_researcher_only(
    settings: Settings, session_factory: sessionmaker[Session], monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("DATABASE_URL", settings.database_url)
    researchers(capsys, monkeypatch, "add", "ada", "--password-stdin", stdin="ada's password\n")
    monkeypatch.setenv("RESEARCHER_PASSWORD", "the lab's old shared password")
    app = create_app(Settings(database_url=settings.database_url, data_dir=settings.data_dir))
    try:
        with TestClient(app) as client:
            assert login(client, "the lab's old shared password").status_code == 303  # as scripts always did
        ada = account(session_factory, "ada")
        assert ada is not None and verify_password("ada's password", ada.password_hash)
    finally:
        app.state.engine.dispose()


def test_who_created_each_experiment_and_who_exported_what_is_shown(
    env: Settings, settings: Settings, session_factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    researchers(capsys, monkeypatch, "add", "ada", "--password-stdin", stdin="ada's password\n")
    researchers(capsys, monkeypatch, "add", "grace", "--password-stdin", stdin="grace's password\n")
    app = create_app(settings)
    try:
        with TestClient(app) as ada, TestClient(app) as grace:
            login(ada, "ada's password", username="ada")
            login(grace, "grace's password", username="grace")
            source = create_experiment(grace)  # through the web form
            response = ada.post(f"/experiments/{source}/clone", data={"csrf_token": page_csrf(ada)}, follow_redirects=False)
            assert response.status_code == 303
            copy_id = int(response.headers["location"].split("/")[2].split("?")[0])
            assert grace.get(f"/experiments/{copy_id}/export/labels.csv").status_code == 200
            assert ada.get(f"/experiments/{copy_id}/export.zip").status_code == 200
            assert "by <strong>grace</strong>" in ada.get(f"/experiments/{source}").text
            page = grace.get(f"/experiments/{copy_id}").text
            assert "by <strong>ada</strong>" in page  # a copy is made by whoever cloned it
            exports = page[page.index('id="exports"'):]
            assert exports.index("<td>ada</td><td>zip</td>") < exports.index("<td>grace</td><td>labels</td>")
        with session_factory() as session:
            assert session.get(Experiment, source).created_by.username == "grace"  # type: ignore[union-attr]
            assert session.get(Experiment, copy_id).created_by.username == "ada"  # type: ignore[union-attr]
            records = session.scalars(select(ExportRecord).order_by(ExportRecord.id)).all()
            assert [(r.researcher.username, r.what) for r in records] == [("grace", "labels"), ("ada", "zip")]  # type: ignore[union-attr]
    finally:
        app.state.engine.dispose()
