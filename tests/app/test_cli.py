"""The researcher's command line: the same services as the web pages, from the shell."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app import cli
from app.models import Assignment, Experiment, Participant, Run
from app.settings import Settings

SPEC = {
    "name": "Hopper backflip",
    "env_id": "Hopper-v5",
    "env_kwargs": {"terminate_when_unhealthy": False},
    "instructions": "Reward **backflips**.",
    "conditions": [{"kind": "rating", "n_classes": 2}, {"kind": "preference"}],
    "ground_truth_meaningful": False,
}


@pytest.fixture
def env(settings: Settings, monkeypatch: pytest.MonkeyPatch) -> Settings:
    monkeypatch.setenv("DATABASE_URL", settings.database_url)
    monkeypatch.setenv("PUBLIC_URL", "https://study.example")
    return settings


def run_cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, list[list[str]], str]:
    code = cli.main(list(args))
    out, err = capsys.readouterr()
    return code, [line.split("\t") for line in out.strip().splitlines()], err


def test_create_an_experiment_and_add_balanced_participants(
    env: Settings, session_factory: sessionmaker[Session], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = tmp_path / "experiment.json"
    spec.write_text(json.dumps(SPEC))
    code, out, _ = run_cli(capsys, "experiments", "create", "--file", str(spec))
    assert code == 0
    experiment_id = int(out[0][0])

    code, out, _ = run_cli(capsys, "participants", "add", str(experiment_id), "-n", "6", "--seed", "1")
    assert code == 0
    header, *rows = out
    assert header == ["code", "url"] and len(rows) == 6
    assert all(url.startswith("https://study.example/p/") for _, url in rows)

    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        assert experiment.env_kwargs == {"terminate_when_unhealthy": False}
        assert session.scalar(select(func.count(Participant.id))) == 6
        assert session.scalar(select(func.count(Run.id)).where(Run.status == "waiting")) == 12
        first = session.execute(
            select(Run.feedback_kind).join(Assignment, Assignment.run_id == Run.id).where(Assignment.position == 0)
        ).scalars().all()
        assert sorted(first) == ["preference"] * 3 + ["rating"] * 3

    code, out, _ = run_cli(capsys, "participants", "list", str(experiment_id))
    assert code == 0 and len(out) == 7
    code, out, _ = run_cli(capsys, "experiments", "list")
    assert out[1][1] == "Hopper backflip"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"env_id": "NoSuchEnv-v0"}, "unknown gymnasium environment"),
        ({"conditions": [{"kind": "rating", "n_classes": 1}]}, "invalid experiment file"),
        ({"surprise": 1}, "invalid experiment file"),
    ],
)
def test_a_bad_experiment_file_is_refused_and_stores_nothing(
    env: Settings, session_factory: sessionmaker[Session], tmp_path: Path, capsys: pytest.CaptureFixture[str],
    change: dict, message: str,
) -> None:
    spec = tmp_path / "experiment.json"
    spec.write_text(json.dumps({**SPEC, **change}))
    code, _, err = run_cli(capsys, "experiments", "create", "--file", str(spec))
    assert code == 2 and message in err
    with session_factory() as session:
        assert session.scalar(select(func.count(Experiment.id))) == 0


def test_unknown_experiment_is_a_clear_error(env: Settings, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(capsys, "participants", "add", "999", "-n", "2")
    assert code == 2 and err.startswith("error:")


def test_export_writes_every_table_as_the_web_export_does(
    env: Settings, study, researcher_client, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, _ = run_cli(capsys, "export", str(study.experiment_id), "--out", str(tmp_path / "csv"))
    assert code == 0
    for table in ("labels", "participants", "questionnaires", "runs", "metrics"):
        web = researcher_client.get(f"/experiments/{study.experiment_id}/export/{table}.csv")
        assert (tmp_path / "csv" / f"{table}.csv").read_bytes() == web.content
