"""The researcher's command line: the same services as the web pages, from the shell."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app import __main__ as app_main
from app import cli
from app.conditions import shown_conditions
from app.export import tables
from app.models import Assignment, Experiment, Label, Participant, Run, utcnow
from app.participants import flow
from app.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "paper-study.yaml"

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
    assert [line[0] for line in out] == [str(tmp_path / "csv" / f"{t}.csv") for t in tables.TABLES]
    for table in tables.TABLES:
        web = researcher_client.get(f"/experiments/{study.experiment_id}/export/{table}.csv")
        assert (tmp_path / "csv" / f"{table}.csv").read_bytes() == web.content


def test_an_export_from_the_shell_is_in_the_experiments_export_log(
    env: Settings, study, session_factory: sessionmaker[Session], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.accounts.service import export_history

    code, _, _ = run_cli(capsys, "export", str(study.experiment_id), "--out", str(tmp_path / "csv"))
    assert code == 0
    with session_factory() as session:
        (record,) = export_history(session, experiment_id=study.experiment_id)
        assert record.researcher_id is None and record.what.startswith("all tables, shell (")


def count_experiments(session_factory: sessionmaker[Session]) -> int:
    with session_factory() as session:
        return session.scalar(select(func.count(Experiment.id))) or 0


def test_the_example_study_loads_through_the_cli(
    env: Settings, session_factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = run_cli(capsys, "experiments", "create", "--file", str(EXAMPLE))
    assert (code, err) == (0, "")
    spec = yaml.safe_load(EXAMPLE.read_text(encoding="utf-8"))
    with session_factory() as session:
        experiment = session.get(Experiment, int(out[0][0]))
        assert experiment is not None
        for key, value in spec.items():  # every field as the file gives it (text stripped, as the form does)
            stored = getattr(experiment, key)
            if key == "conditions":  # stored as their labels, a rating's count shown beside them
                stored = shown_conditions(stored)
            assert stored == (value.strip() if isinstance(value, str) else value), key
        assert experiment.conditions == [{"kind": "rating", "class_labels": ["bad", "good"]}, {"kind": "preference"}]


def test_yaml_and_json_files_make_the_same_experiment(
    env: Settings, session_factory: sessionmaker[Session], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    as_yaml = tmp_path / "experiment.yml"
    as_yaml.write_text(
        "name: Hopper backflip\n"
        "env_id: Hopper-v5\n"
        "env_kwargs: {terminate_when_unhealthy: false}\n"
        "instructions: Reward **backflips**.\n"
        "conditions:\n  - {kind: rating, n_classes: 2}\n  - kind: preference\n"
        "ground_truth_meaningful: no\n",
        encoding="utf-8",
    )
    as_json = tmp_path / "experiment.json"
    as_json.write_text(json.dumps(SPEC), encoding="utf-8")
    ids = []
    for path in (as_yaml, as_json):
        code, out, _ = run_cli(capsys, "experiments", "create", "--file", str(path), "--json")
        assert code == 0
        created = json.loads("\n".join("\t".join(line) for line in out))
        assert created["name"] == "Hopper backflip"
        ids.append(created["id"])
    columns = ["name", "env_id", "env_kwargs", "instructions", "conditions", "ground_truth_meaningful", "flow",
               "condition_minutes", "break_minutes", "practice_queries", "segment_seconds", "total_steps"]
    with session_factory() as session:
        a, b = (session.get(Experiment, i) for i in ids)
        assert {c: getattr(a, c) for c in columns} == {c: getattr(b, c) for c in columns}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("name: [unclosed\nenv_id: Hopper-v5\n", "is not valid YAML"),
        ("name: a\n  env_id: b: c\n", "is not valid YAML"),
        ("- name: a list, not a mapping\n", "must be a mapping of the experiment's fields (name: ..., env_id: ...), not a list"),
        ("just text\n", "not the single value 'just text'"),
        ("", "is empty; it needs the experiment's fields"),
        ("name: twice\nenv_id: Hopper-v5\nname: again\nconditions: [{kind: preference}]\n",
         "the key 'name' is given twice (line 3)"),
        ("name: x\nenv_id: Hopper-v5\nconditions: [{kind: rating, n_classes: 1}]\n",
         "invalid experiment file"),
        ("name: x\nenv_id: Hopper-v5\nconditions: []\n",
         "conditions: List should have at least 1 item after validation, not 0"),
        ("env_id: Hopper-v5\nconditions: [{kind: preference}]\n", "  name: Field required"),
        ("name: x\nenv_id: Hopper-v5\ncondition_minutes: soon\nconditions: [{kind: preference}]\n",
         "  condition_minutes: Input should be a valid number"),
        ("name: x\nenv_id: Hopper-v5\nenv_kwargs: {flips: true}\nconditions: [{kind: preference}]\n",
         "Hopper-v5 has no option flips; its options are:"),
        ("name: x\nenv_id: CartPole-v1\nconditions: [{kind: preference}]\n", "is not a MuJoCo environment"),
    ],
)
def test_a_malformed_or_invalid_yaml_file_is_refused_and_stores_nothing(
    env: Settings, session_factory: sessionmaker[Session], tmp_path: Path, capsys: pytest.CaptureFixture[str],
    text: str, message: str,
) -> None:
    spec = tmp_path / "experiment.yaml"
    spec.write_text(text, encoding="utf-8")
    code, out, err = run_cli(capsys, "experiments", "create", "--file", str(spec))
    assert code == 2 and out == []
    assert err.startswith("error: ") and str(spec) in err and message in err, err
    assert "Traceback" not in err and "errors.pydantic.dev" not in err
    assert count_experiments(session_factory) == 0


def test_a_missing_file_is_a_clear_error(
    env: Settings, session_factory: sessionmaker[Session], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = run_cli(capsys, "experiments", "create", "--file", str(tmp_path / "nope.yaml"))
    assert code == 2 and err.startswith(f"error: cannot read {tmp_path / 'nope.yaml'}")
    assert count_experiments(session_factory) == 0


def create_example(capsys: pytest.CaptureFixture[str]) -> int:
    code, out, _ = run_cli(capsys, "experiments", "create", "--file", str(EXAMPLE))
    assert code == 0
    return int(out[0][0])


def test_participants_as_json(
    env: Settings, session_factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str]
) -> None:
    experiment_id = create_example(capsys)
    assert cli.main(["participants", "add", str(experiment_id), "-n", "2", "--seed", "3", "--json"]) == 0
    added = json.loads(capsys.readouterr().out)
    with session_factory() as session:
        participants = session.scalars(select(Participant).order_by(Participant.id)).all()
        assert added == [{"code": p.code, "url": f"https://study.example/p/{p.token}"} for p in participants]
        orders = [[a.run.feedback_kind for a in p.assignments] for p in participants]
    assert sorted(orders) == [["preference", "rating"], ["rating", "preference"]]

    assert cli.main(["participants", "list", str(experiment_id), "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    names = {"rating": "rating-2", "preference": "preference"}
    assert listed == [
        {"code": a["code"], "url": a["url"], "stage": "not started", "order": [names[k] for k in order],
         "labels": {names[k]: 0 for k in order},
         "conditions": [{"name": names[k], "state": "not started", "labels": 0, "skipped": 0} for k in order]}
        for a, order in zip(added, orders)
    ]  # fmt: skip


def test_status_counts_participants_by_stage_runs_by_status_and_labels(
    env: Settings, session_factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str], study,
) -> None:
    experiment_id = create_example(capsys)
    assert run_cli(capsys, "participants", "add", str(experiment_id), "-n", "3", "--seed", "1")[0] == 0
    with session_factory() as session:
        first = session.scalars(
            select(Participant).where(Participant.experiment_id == experiment_id).order_by(Participant.id)
        ).first()
        flow.start(session, participant=first, now=utcnow())  # opened the link: on the consent page
        # In the conftest study (open flow, rating-4): 2 labels and a practice, an undone and a
        # skipped one, which do not count.
        other = session.scalars(select(Participant).where(Participant.token == study.token)).one()
        for n, fields in enumerate(
            [{"rating": 1}, {"rating": 3}, {"rating": 0, "practice": True}, {"rating": 2, "undone_at": utcnow()},
             {"skipped": True}]
        ):  # fmt: skip
            session.add(Label(client_id=f"label-{n}", query_id=study.query_ids[n], participant_id=other.id,
                              run_id=study.run_id, **fields))  # fmt: skip
        session.commit()

    code, out, err = run_cli(capsys, "status", "--json")
    assert (code, err) == (0, "")
    statuses = json.loads("\n".join("\t".join(line) for line in out))
    by_id = {s["experiment"]: s for s in statuses}
    example, labelled = by_id[experiment_id], by_id[study.experiment_id]
    assert (example["participants"], example["stages"]) == (3, {"not started": 2, "consent": 1})
    assert example["runs"] == {"waiting": 4, "queued": 2, "running": 0, "done": 0, "failed": 0, "paused": 0, "stopped": 0}
    assert (example["labels"], example["labels_by_condition"]) == (0, {"rating-2": 0, "preference": 0})
    assert (labelled["participants"], labelled["stages"]) == (2, {"condition 1 (rating-4)": 2})
    assert (labelled["labels"], labelled["labels_by_condition"]) == (2, {"rating-4": 2})

    code, out, _ = run_cli(capsys, "status", str(experiment_id))
    assert code == 0
    assert ["\t".join(line) for line in out] == [
        f"experiment {experiment_id}: Hopper backflip — rating vs preference (Hopper-v5, study flow)",
        "  participants  3: not started 2 · consent 1",
        "  runs          6: waiting 4 · queued 2",
        "  labels        0",
        "  workers       0 alive",
        "  training      none of its runs",
        "  labelling     0, waiting for clips 0",
    ]
    code, _, err = run_cli(capsys, "status", "999")
    assert code == 2 and err == "error: no such experiment\n"


@pytest.mark.slow
def test_python_m_app_runs_the_same_commands(
    env: Settings, session_factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str]
) -> None:
    assert app_main.main(["experiments", "create", "--file", str(EXAMPLE)]) == 0
    experiment_id = int(capsys.readouterr().out)
    assert app_main.main(["participants", "add", str(experiment_id), "-n", "1", "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)) == 1
    # And as a real process, as a researcher types it.
    result = subprocess.run(
        [sys.executable, "-m", "app", "status", str(experiment_id), "--json"],
        cwd=ROOT, env={**os.environ, "DATABASE_URL": env.database_url}, capture_output=True, text=True, timeout=120, check=False,
    )
    assert result.returncode == 0, result.stderr
    (status,) = json.loads(result.stdout)
    assert (status["experiment"], status["participants"]) == (experiment_id, 1)
    bad = subprocess.run(
        [sys.executable, "-m", "app", "participants", "add", "999", "-n", "1"],
        cwd=ROOT, env={**os.environ, "DATABASE_URL": env.database_url}, capture_output=True, text=True, timeout=120, check=False,
    )
    assert (bad.returncode, bad.stdout, bad.stderr) == (2, "", "error: no such experiment\n")


def test_an_unmigrated_database_is_a_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("DATABASE_URL", f"sqlite:///{tmp_path / 'empty.db'}")
    code, _, err = run_cli(capsys, "status")
    assert code == 1 and "python -m app migrate" in err and "Traceback" not in err


def test_the_enrolment_link_from_the_shell(
    env: Settings, session_factory: sessionmaker[Session], capsys: pytest.CaptureFixture[str]
) -> None:
    with session_factory() as session:
        experiment = Experiment(name="crowd", env_id="HalfCheetah-v5", env_kwargs={}, conditions=SPEC["conditions"])
        session.add(experiment)
        session.commit()
        eid = str(experiment.id)
    code, _, err = run_cli(capsys, "enrolment", "show", eid)
    assert code == 2 and "has no enrolment link" in err
    code, _, err = run_cli(capsys, "enrolment", "open", eid)  # a new link needs its cap
    assert code == 2 and "Participants at most" in err
    code, _, err = run_cli(capsys, "enrolment", "open", eid, "--cap", "20", "--completion-url", "javascript:alert(1)")
    assert code == 2 and "Completion URL" in err
    code, _, _ = run_cli(capsys, "enrolment", "show", eid)
    assert code == 2  # nothing was stored

    assert cli.main(["enrolment", "open", eid, "--cap", "20", "--completion-code", "C1A2", "--json"]) == 0
    link = json.loads(capsys.readouterr().out)
    assert link["url"].startswith("https://study.example/join/") and len(link["url"].rsplit("/", 1)[1]) >= 22
    assert link["parameters"] == ["PROLIFIC_PID", "STUDY_ID", "SESSION_ID"] and link["open"] is True
    assert link["completion_url"] == "https://app.prolific.com/submissions/complete?cc={code}"

    code, out, _ = run_cli(capsys, "enrolment", "open", eid, "--cap", "30", "--declined-code", "NO")
    header, row = out
    shown = dict(zip(header, row))
    assert (shown["url"], shown["cap"], shown["completion_code"], shown["declined_code"]) == (link["url"], "30", "C1A2", "NO")
    assert run_cli(capsys, "enrolment", "close", eid)[1][1][1] == "False"
    assert run_cli(capsys, "enrolment", "reopen", eid)[1][1][1] == "True"
    assert cli.main(["enrolment", "open", eid, "--platform", "mturk", "--json"]) == 0
    mturk = json.loads(capsys.readouterr().out)
    assert mturk["parameters"] == ["workerId", "assignmentId", "hitId"] and mturk["completion_url"] is None
    assert cli.main(["enrolment", "open", eid, "--full-code", "FULL1", "--max-wait-minutes", "4", "--json"]) == 0
    full = json.loads(capsys.readouterr().out)
    assert (full["full_code"], full["max_wait_minutes"]) == ("FULL1", 4.0)
    assert app_main.main(["enrolment", "show", eid]) == 0  # also as `python -m app enrolment ...`
