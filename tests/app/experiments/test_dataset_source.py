"""An experiment's clips from a Minari dataset: which datasets the form, the experiment file and the
checks take, and why the others are refused with nothing stored."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from alembic import command
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, func, inspect, select
from sqlalchemy.orm import Session, sessionmaker

from app import cli
from app.environments import make_env
from app.experiments import dataset_source
from app.experiments.dataset_source import INFOS, REPLAY, DatasetRefused, check_source
from app.experiments.forms import FormErrors, parse_experiment_form
from app.migrate import alembic_config
from app.models import Experiment
from app.settings import Settings
from tests.app.conftest import page_csrf
from tests.app.experiments.test_forms import experiment_form
from tests.minari_data import make_dataset


sqlite_only = pytest.mark.parametrize("backend", ["sqlite"], indirect=True)  # no query depends on the database

CHEETAH = "HalfCheetah-v5"


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Minari root with one dataset of each kind, 4 episodes of 60 steps each."""
    root = tmp_path_factory.mktemp("minari")
    make_dataset(root, "tests/states-v0", steps=60)
    make_dataset(root, "tests/replay-v0", steps=60, states=False)
    make_dataset(root, "tests/unseeded-v0", steps=60, states=False, seeded=False)
    # Recorded as drawn, applied halved: replaying the recorded actions goes elsewhere.
    make_dataset(root, "tests/elsewhere-v0", steps=60, states=False, action_scale=0.5)
    return root


@pytest.fixture
def local(root: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The module's root as the local Minari root."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def check(choice: str, env_id: str = CHEETAH, **kwargs: object) -> dataset_source.Source:
    return check_source(choice, env_id=env_id, env_kwargs=kwargs.pop("env_kwargs", {}), segment_steps=20, **kwargs)  # type: ignore[arg-type]


def test_a_dataset_with_states_in_its_infos_by_id_or_by_folder(local: Path) -> None:
    by_id = check("tests/states-v0")
    assert (by_id.choice, by_id.states, by_id.episodes, by_id.steps, by_id.segments) == ("tests/states-v0", INFOS, 4, 240, 12)
    by_folder = check(str(local / "tests" / "states-v0"))
    assert by_folder.choice == str((local / "tests" / "states-v0").resolve()) and by_folder.states == INFOS
    assert check(str(local / "tests" / "states-v0" / "data")).dataset_id == "tests/states-v0"


def test_a_dataset_without_states_is_replayed_from_its_seeds_to_the_same_states(local: Path) -> None:
    assert check("tests/replay-v0").states == REPLAY
    env = make_env(CHEETAH)
    try:
        found = []
        for name, states in (("tests/states-v0", INFOS), ("tests/replay-v0", REPLAY)):
            _, dataset = dataset_source.open_dataset(name)
            episode = next(iter(dataset_source.episodes(dataset, [2])))
            found.append(dataset_source.episode_states(env, episode, dataset_source.episode_metadata(dataset)[2], states))
    finally:
        env.close()
    (qpos_a, qvel_a), (qpos_b, qvel_b) = found
    assert qpos_a.shape == (60, 9) and qvel_a.shape == (60, 9)
    np.testing.assert_allclose(qpos_b, qpos_a, atol=1e-9)
    np.testing.assert_allclose(qvel_b, qvel_a, atol=1e-9)


def test_no_states_and_a_replay_that_goes_elsewhere_is_refused_with_both_reasons(local: Path) -> None:
    with pytest.raises(DatasetRefused) as refused:
        check("tests/elsewhere-v0")
    message = str(refused.value)
    assert "cannot be rendered" in message and "infos hold no qpos and qvel" in message
    assert "replaying episode 0's actions from reset(seed=0) does not give its stored observations" in message
    with pytest.raises(DatasetRefused, match="infos hold no qpos and qvel, and its episodes record no seed"):
        check("tests/unseeded-v0")


def test_an_unknown_dataset_is_refused(local: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetRefused, match=r"no Minari dataset tests/none-v0: no such folder, and no dataset of that "
                                             r"id in the local Minari root .*; datasets are not downloaded"):  # fmt: skip
        check("tests/none-v0")
    with pytest.raises(DatasetRefused, match="no Minari dataset /nowhere/at-all"):
        check("/nowhere/at-all")
    with pytest.raises(DatasetRefused, match="is not a Minari dataset: it holds no metadata.json"):
        check(str(tmp_path))
    with pytest.raises(DatasetRefused, match="no Minari dataset"):
        check("../tests/states-v0")  # an id stays inside the root


def test_a_dataset_of_another_env_or_other_options_is_refused(local: Path) -> None:
    with pytest.raises(DatasetRefused, match="was collected in HalfCheetah-v5, not in the experiment's Hopper-v5"):
        check("tests/states-v0", env_id="Hopper-v5")
    with pytest.raises(DatasetRefused, match=r'made with the options \{\}, and the experiment\'s are \{"reset_noise_scale": 0.2\}'):
        check("tests/states-v0", env_kwargs={"reset_noise_scale": 0.2})


def test_a_clip_longer_than_every_episode_is_refused(local: Path) -> None:
    with pytest.raises(DatasetRefused, match=r"episodes are at most 60 steps long, shorter than a clip of 80 steps \(4 s\)"):
        check_source("tests/states-v0", env_id=CHEETAH, env_kwargs={}, segment_seconds=4.0)


# --- the form, the experiment file, the database ---------------------------------------------------


def _count(session_factory: sessionmaker[Session]) -> int:
    with session_factory() as session:
        return session.scalar(select(func.count()).select_from(Experiment)) or 0


def cheetah_form(**overrides: str) -> dict[str, str]:
    return experiment_form(env_id=CHEETAH, env_kwargs="{}", segment_seconds="1", **overrides)


@sqlite_only
def test_the_form_stores_the_dataset_and_refuses_a_bad_one_with_nothing_stored(
    researcher_client: TestClient, session_factory: sessionmaker[Session], local: Path
) -> None:
    assert 'name="source_dataset"' in researcher_client.get("/experiments/new").text
    for choice, error in (
        ("tests/none-v0", "no Minari dataset tests/none-v0"),
        ("tests/states-v0", "was collected in HalfCheetah-v5, not in the experiment&#39;s Hopper-v5"),
        ("tests/elsewhere-v0", "cannot be rendered"),
    ):
        form = cheetah_form(source_dataset=choice) if "Hopper" not in error else experiment_form(source_dataset=choice)
        token = page_csrf(researcher_client, "/experiments/new")
        page = researcher_client.post("/experiments/new", data={"csrf_token": token, **form})
        assert page.status_code == 422 and "Nothing was saved" in page.text and error in page.text, choice
    assert _count(session_factory) == 0
    token = page_csrf(researcher_client, "/experiments/new")
    created = researcher_client.post(
        "/experiments/new", data={"csrf_token": token, **cheetah_form(source_dataset=" tests/states-v0 ")},
        follow_redirects=False,
    )  # fmt: skip
    assert created.status_code == 303, created.text
    with session_factory() as session:
        (experiment,) = session.scalars(select(Experiment))
        assert experiment.source_dataset == "tests/states-v0"
        experiment_id = experiment.id
    page = researcher_client.get(f"/experiments/{experiment_id}").text
    assert "Clips from" in page and "tests/states-v0" in page
    assert 'value="tests/states-v0"' in researcher_client.get(f"/experiments/{experiment_id}/edit").text


def test_an_empty_field_is_a_live_run() -> None:
    parsed = parse_experiment_form(cheetah_form(source_dataset="  "))
    assert parsed.source_dataset is None


def test_the_form_names_the_field_of_a_refused_dataset(local: Path) -> None:
    with pytest.raises(FormErrors) as errors:
        parse_experiment_form(cheetah_form(source_dataset="tests/unseeded-v0"))
    assert list(errors.value.errors) == ["source_dataset"]
    assert "record no seed" in errors.value.errors["source_dataset"]


@sqlite_only
def test_an_experiment_file_names_a_dataset(
    settings: Settings, session_factory: sessionmaker[Session], local: Path, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    monkeypatch.setenv("DATABASE_URL", settings.database_url)
    spec = {"name": "Cheetah clips", "env_id": CHEETAH, "conditions": [{"kind": "rating", "n_classes": 4}],
            "flow": "open", "segment_steps": 20}  # fmt: skip
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump({**spec, "source_dataset": "tests/replay-v0", "env_id": "Swimmer-v5"}))
    assert cli.main(["experiments", "create", "--file", str(path)]) == 2
    assert "source_dataset: tests/replay-v0 was collected in HalfCheetah-v5, not in the experiment's Swimmer-v5" in (
        capsys.readouterr().err
    )
    assert _count(session_factory) == 0
    folder = local / "tests" / "replay-v0"
    path.write_text(yaml.safe_dump({**spec, "source_dataset": str(folder)}))
    assert cli.main(["experiments", "create", "--file", str(path)]) == 0
    with session_factory() as session:
        (experiment,) = session.scalars(select(Experiment))
        assert experiment.source_dataset == str(folder.resolve())


@sqlite_only
def test_migration_0010_adds_the_column_and_takes_it_away(unmigrated_database_url: str) -> None:
    config = alembic_config(unmigrated_database_url)
    command.upgrade(config, "0010")
    engine = create_engine(unmigrated_database_url)
    try:
        assert "source_dataset" in {c["name"] for c in inspect(engine).get_columns("experiment")}
        command.downgrade(config, "0009")
        assert "source_dataset" not in {c["name"] for c in inspect(engine).get_columns("experiment")}
    finally:
        engine.dispose()
