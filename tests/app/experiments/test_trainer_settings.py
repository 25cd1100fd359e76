"""An experiment's trainer settings: set in the form or the experiment file, refused at creation
when the trainer would refuse them, shown on the experiment page, and built by the trainer."""

from __future__ import annotations

import html
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from app import cli
from app.experiments.trainer_settings import TrainerConfigError, check_trainer_config
from app.models import Experiment, Run
from app.settings import Settings
from run_settings.run import run_config_from_experiment
from tests.app.conftest import page_csrf
from tests.app.experiments.test_forms import count, create, experiment_form, get

ROOT = Path(__file__).resolve().parents[3]
EXAMPLE = ROOT / "examples" / "paper-study.yaml"


@pytest.mark.parametrize(
    ("settings_", "key", "message"),
    [
        ({"ppo": {"learning_rate": "fast"}}, "ppo.learning_rate", "must be float"),
        ({"ppo": {"n_steps": True}}, "ppo.n_steps", "must be int"),
        ({"ppo": {"learning_rat": 0.1}}, "ppo.learning_rat", "unknown PPOConfig settings"),
        ({"reward": {"n_members": 2.5}}, "reward.n_members", "must be int"),
        ({"render": "big"}, "render", "must be a JSON object"),
        ({"pool_siz": 10}, "pool_siz", "is not a trainer setting"),
        ({"total_steps": 10}, "total_steps", "experiment's own fields"),
        ({"reward_source": "env"}, "reward_source", "for benchmark runs"),  # a study's runs learn from its people
    ],
)
def test_a_setting_the_trainer_refuses_is_named(settings_: dict, key: str, message: str) -> None:
    with pytest.raises(TrainerConfigError, match=message) as caught:
        check_trainer_config(settings_, env_id="HalfCheetah-v5")
    assert caught.value.key == key


def test_settings_the_trainer_takes_are_kept() -> None:
    good = {"ppo": {"learning_rate": 1e-4, "n_epochs": 5, "gamma": 1}, "reward": {"n_members": 5}, "pool_size": 100}
    assert check_trainer_config(good, env_id="HalfCheetah-v5") == good
    assert check_trainer_config({}, env_id="HalfCheetah-v5") == {}


def test_the_form_refuses_a_bad_setting_and_stores_nothing(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    before = count(session_factory, Experiment)
    token = page_csrf(researcher_client, "/experiments/new")
    form = experiment_form(trainer_config='{"ppo": {"learning_rate": "fast"}}')
    response = researcher_client.post("/experiments/new", data={"csrf_token": token, **form})
    assert response.status_code == 422
    assert 'id="trainer_config-error"' in response.text
    assert "ppo.learning_rate: must be float" in html.unescape(response.text)
    assert "<details class=\"card advanced\" open>" in response.text  # the error is not hidden
    assert count(session_factory, Experiment) == before


def test_settings_from_the_form_are_stored_shown_and_built_by_the_trainer(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    settings_ = {"ppo": {"learning_rate": 0.0001}, "reward": {"n_members": 5}}
    experiment_id = create(researcher_client, trainer_config=json.dumps(settings_), segment_steps="40")
    experiment = get(session_factory, experiment_id)
    assert (experiment.trainer_config, experiment.segment_steps) == (settings_, 40)
    page = html.unescape(researcher_client.get(f"/experiments/{experiment_id}").text)
    assert json.dumps(settings_, separators=(",", ":")) in page.replace(": ", ":").replace(", ", ",")
    assert "40 steps" in page
    run = Run(id=1, feedback_kind="rating", class_labels=["bad", "good"], total_steps=10_000, seed=0)
    built = run_config_from_experiment(experiment, run, segment_steps=40, data_dir=Path("/tmp"))
    assert (built.ppo.learning_rate, built.reward.n_members) == (0.0001, 5)
    edit_page = researcher_client.get(f"/experiments/{experiment_id}/edit").text
    assert "learning_rate" in html.unescape(edit_page)  # the edit form shows what is set


def test_the_cli_refuses_a_bad_setting_with_exit_status_2(
    settings: Settings, session_factory: sessionmaker[Session], monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str], tmp_path: Path,
) -> None:
    monkeypatch.setenv("DATABASE_URL", settings.database_url)
    data = yaml.safe_load(EXAMPLE.read_text())
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**data, "trainer_config": {"reward": {"n_members": "five"}}}))
    assert cli.main(["experiments", "create", "--file", str(bad)]) == 2
    assert "trainer_config: reward.n_members: must be int" in capsys.readouterr().err
    assert count(session_factory, Experiment) == 0

    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump({**data, "trainer_config": {"reward": {"n_members": 5}}}))
    assert cli.main(["experiments", "create", "--file", str(good)]) == 0
    experiment_id = int(capsys.readouterr().out.strip())
    assert get(session_factory, experiment_id).trainer_config == {"reward": {"n_members": 5}}


def test_checking_settings_leaves_torch_and_mujoco_out_of_the_web_process() -> None:
    """A web process checks a trainer_config at creation; the trainer's heavy libraries (about
    240 MB and 3 s to import) stay out of it."""
    script = (
        "import sys\n"
        "from app.experiments.trainer_settings import check_trainer_config\n"
        "check_trainer_config({'ppo': {'learning_rate': 0.0001}, 'reward': {'epochs': 5}, 'render': {'width': 128}},"
        " env_id='HalfCheetah-v5')\n"
        "print(sorted(m for m in ('torch', 'mujoco', 'av', 'stable_baselines3', 'gymnasium') if m in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


# --- bounds (issue #28): each value a run uses is refused where it enters, naming its key ----

NAN, INF = float("nan"), float("inf")


def _deep(depth: int) -> list:
    value: list = []
    for _ in range(depth):
        value = [value]
    return value


OUT_OF_BOUNDS = [
    ({"ppo": {"learning_rate": NAN}}, "ppo.learning_rate"),
    ({"ppo": {"learning_rate": INF}}, "ppo.learning_rate"),
    ({"ppo": {"learning_rate": -INF}}, "ppo.learning_rate"),
    ({"ppo": {"learning_rate": 0}}, "ppo.learning_rate"),
    ({"reward": {"lr": NAN}}, "reward.lr"),
    ({"retrain_idle_s": NAN}, "retrain_idle_s"),
    ({"retrain_idle_s": INF}, "retrain_idle_s"),
    ({"seed": 2**70}, "seed"),
    ({"seed": -1}, "seed"),
    ({"reward": {"epochs": 2**70}}, "reward.epochs"),
    ({"pool_size": 10**9}, "pool_size"),
    ({"reward": {"n_members": 10**9}}, "reward.n_members"),
    ({"render": {"width": 10**9, "height": 10**9}}, "render.width"),
    ({"render": {"height": 8}}, "render.height"),
    ({"ppo": {"net_arch": [10**9]}}, "ppo.net_arch"),
    ({"ppo": {"net_arch": _deep(2000)}}, "ppo.net_arch"),
    ({"ppo": {"net_arch": {"a": {"b": {"c": {"d": 1}}}}}}, "ppo.net_arch"),
]


@pytest.mark.parametrize(("settings_", "key"), OUT_OF_BOUNDS)
def test_a_setting_out_of_bounds_is_named(settings_: dict, key: str) -> None:
    with pytest.raises(TrainerConfigError) as caught:
        check_trainer_config(settings_, env_id="HalfCheetah-v5")
    assert caught.value.key == key
    assert str(caught.value).startswith(f"{key}: ")


def test_settings_at_their_bounds_are_kept() -> None:
    edge = {
        "ppo": {"learning_rate": 1, "net_arch": [4096, 1]}, "reward": {"n_members": 100, "epochs": 10_000},
        "render": {"width": 2048, "height": 16}, "seed": 2**32 - 1, "pool_size": 100_000, "retrain_idle_s": 0,
    }  # fmt: skip
    assert check_trainer_config(edge, env_id="HalfCheetah-v5") == edge


def test_the_trainer_refuses_what_the_form_refuses() -> None:
    """One definition: the dataclasses' own checks, which the app's checker runs."""
    experiment = SimpleNamespace(
        trainer_config={"pool_size": 10**9}, env_id="HalfCheetah-v5", env_kwargs={}, query_selection="uniform",
        queue_size=10, retrain_every=10,
    )  # fmt: skip
    run = SimpleNamespace(id=1, feedback_kind="rating", n_classes=2, total_steps=10_000, seed=0)
    with pytest.raises(ValueError, match="pool_size must be a whole number from 1 to 100,000"):
        run_config_from_experiment(experiment, run, segment_steps=40, data_dir=Path("/tmp"))


BAD_FORM_SETTINGS = [
    ('{"ppo": {"net_arch": ' + "[" * 2000 + "]" * 2000 + "}}", "Trainer settings", "nested far too deep"),
    ('{"ppo": {"net_arch": ' + "[" * 900 + "]" * 900 + "}}", "ppo.net_arch", "nested too deep"),
    ('{"ppo": {"learning_rate": NaN}}', "ppo.learning_rate", "learning_rate must be a finite number above 0"),
    ('{"reward": {"lr": Infinity}}', "reward.lr", "lr must be a finite number above 0"),
    ('{"retrain_idle_s": -Infinity}', "retrain_idle_s", "retrain_idle_s must be a finite number from 0"),
    ('{"seed": 1180591620717411303424}', "seed", "seed must be a whole number from 0 to 4,294,967,295"),
    ('{"reward": {"epochs": 1180591620717411303424}}', "reward.epochs", "epochs must be a whole number from 1"),
    ('{"pool_size": 1000000000}', "pool_size", "pool_size must be a whole number from 1 to 100,000"),
    ('{"reward": {"n_members": 1000000000}}', "reward.n_members", "n_members must be a whole number from 1 to 100"),
    ('{"render": {"width": 1000000000, "height": 1000000000}}', "render.width", "from 16 to 2,048"),
]


@pytest.mark.parametrize(("text", "key", "message"), BAD_FORM_SETTINGS)
def test_the_form_refuses_settings_out_of_bounds_on_create_and_edit_and_stores_nothing(
    researcher_client: TestClient, session_factory: sessionmaker[Session], text: str, key: str, message: str
) -> None:
    experiment_id = create(researcher_client)
    before = count(session_factory, Experiment)
    token = page_csrf(researcher_client, "/experiments/new")
    created = researcher_client.post("/experiments/new", data={"csrf_token": token, **experiment_form(trainer_config=text)})
    token = page_csrf(researcher_client, f"/experiments/{experiment_id}")
    edited = researcher_client.post(
        f"/experiments/{experiment_id}/edit", data={"csrf_token": token, **experiment_form(trainer_config=text)}
    )
    for response in (created, edited):
        assert response.status_code == 422, response.text[:500]
        assert 'id="trainer_config-error"' in response.text
        page = html.unescape(response.text)
        assert message in page and (key == "Trainer settings" or f"{key}: " in page)
    assert count(session_factory, Experiment) == before
    assert get(session_factory, experiment_id).trainer_config == {}


@pytest.mark.parametrize(
    ("trainer_config", "message"),
    [
        ({"ppo": {"learning_rate": NAN}}, "trainer_config: ppo.learning_rate: learning_rate must be a finite number"),
        ({"seed": 2**70}, "trainer_config: seed: seed must be a whole number from 0"),
        ({"reward": {"n_members": 10**9}}, "trainer_config: reward.n_members: n_members must be a whole number"),
    ],
)
def test_the_cli_refuses_settings_out_of_bounds(
    settings: Settings, session_factory: sessionmaker[Session], monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str], tmp_path: Path, trainer_config: dict, message: str,
) -> None:
    monkeypatch.setenv("DATABASE_URL", settings.database_url)
    data = yaml.safe_load(EXAMPLE.read_text())
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**data, "trainer_config": trainer_config}))  # NaN as YAML's .nan
    assert cli.main(["experiments", "create", "--file", str(bad)]) == 2
    assert message in capsys.readouterr().err
    assert count(session_factory, Experiment) == 0
