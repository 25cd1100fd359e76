"""Env options checked against the env's signature (names, types, ranges, nesting), the same from
the web form and from the CLI's experiment file; and the envs a study may use."""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

import gymnasium
import pytest
import yaml
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from app.experiments.env_options import env_kwargs_problem
from app.models import Experiment
from tests.app.conftest import page_csrf
from tests.app.experiments.test_forms import SPEC, count, create, create_from_file, experiment_form, get, post_form


# Each is refused, with a message naming the option.
BAD_OPTIONS = [
    ({"ctrl_cost_weight": float("nan")}, "option ctrl_cost_weight must be a number"),
    ({"ctrl_cost_weight": "abc"}, 'option ctrl_cost_weight must be a number, not "abc"'),
    ({"ctrl_cost_weight": 1e300}, "option ctrl_cost_weight must be a number from -1,000,000 to 1,000,000"),
    ({"ctrl_cost_weight": [[[1]]]}, "option ctrl_cost_weight must be a number"),
    ({"xml_file": "/etc/passwd"}, 'option xml_file names a file, and may only be the env\'s own "hopper.xml"'),
    ({"xml_file": "../hopper.xml"}, "option xml_file names a file"),
    ({"frame_skip": 2.5}, "option frame_skip must be a whole number, not 2.5"),
    ({"frame_skip": True}, "option frame_skip must be a whole number, not true"),
    ({"terminate_when_unhealthy": "no"}, 'option terminate_when_unhealthy must be true or false, not "no"'),
    ({"healthy_z_range": [0.7]}, "option healthy_z_range must be a list of 2 values"),
    ({"healthy_z_range": [0.7, "high"]}, "option healthy_z_range item 2 must be a number"),
    ({"default_camera_config": {"distance": 3, "zoom": 2}}, 'option default_camera_config has no key "zoom"'),
    ({"default_camera_config": {"lookat": [0, 0, "up"]}}, 'key "lookat" item 3 must be a number'),
]


GOOD_OPTIONS = [
    {},
    {"terminate_when_unhealthy": False, "ctrl_cost_weight": 0.01, "frame_skip": 4, "forward_reward_weight": 2},
    {"healthy_z_range": [0.5, 1000], "xml_file": "hopper.xml"},
    {"default_camera_config": {"distance": 3, "elevation": -20, "lookat": [0, 0, 1.1], "trackbodyid": 1}},
]


@pytest.mark.parametrize(("options", "message"), BAD_OPTIONS)
def test_a_bad_env_option_is_named(options: dict[str, Any], message: str) -> None:
    problem = env_kwargs_problem("Hopper-v5", gymnasium.spec("Hopper-v5"), options)
    assert problem is not None and problem.startswith("Hopper-v5 ") and message in problem, problem


@pytest.mark.parametrize("options", GOOD_OPTIONS)
def test_options_of_the_env_s_own_types_are_taken(options: dict[str, Any]) -> None:
    assert env_kwargs_problem("Hopper-v5", gymnasium.spec("Hopper-v5"), options) is None


def test_unannotated_envs_are_checked_by_their_defaults_and_unions_by_each_member() -> None:
    # The v4 envs have no annotations: the default's type is the option's.
    v4 = gymnasium.spec("Hopper-v4")
    assert env_kwargs_problem("Hopper-v4", v4, {"healthy_z_range": [0.5, 2], "ctrl_cost_weight": 1}) is None
    assert "must be a number" in (env_kwargs_problem("Hopper-v4", v4, {"ctrl_cost_weight": "x"}) or "")
    ant = gymnasium.spec("Ant-v5")  # main_body: int | str
    assert env_kwargs_problem("Ant-v5", ant, {"main_body": "torso"}) is None
    assert "must be a whole number or text, not [1]" in (env_kwargs_problem("Ant-v5", ant, {"main_body": [1]}) or "")


@pytest.mark.parametrize(("options", "message"), BAD_OPTIONS[:5])
def test_the_form_refuses_a_bad_env_option_with_a_422_naming_it(
    researcher_client: TestClient, session_factory: sessionmaker[Session], options: dict[str, Any], message: str
) -> None:
    response = post_form(researcher_client, env_kwargs=json.dumps(options))
    assert response.status_code == 422, response.text
    assert 'id="env_kwargs-error"' in response.text
    assert message in html.unescape(response.text)
    assert count(session_factory, Experiment) == 0


# Of the right type but out of range: the env would fail or run absurdly (issue #28).
OUT_OF_RANGE = [
    ({"frame_skip": 0}, "HalfCheetah-v5 option frame_skip must be from 1 to 1000, not 0"),
    ({"frame_skip": -1}, "HalfCheetah-v5 option frame_skip must be from 1 to 1000, not -1"),
    ({"frame_skip": 10**6}, "HalfCheetah-v5 option frame_skip must be from 1 to 1000, not 1000000"),
    ({"reset_noise_scale": -0.1}, "HalfCheetah-v5 option reset_noise_scale must be 0 or more, not -0.1"),
]


@pytest.mark.parametrize(("options", "message"), OUT_OF_RANGE)
def test_the_form_refuses_an_env_option_out_of_range_on_create_and_edit(
    researcher_client: TestClient, session_factory: sessionmaker[Session], options: dict[str, Any], message: str
) -> None:
    experiment_id = create(researcher_client, env_id="HalfCheetah-v5", env_kwargs="{}")
    created = post_form(researcher_client, env_id="HalfCheetah-v5", env_kwargs=json.dumps(options))
    token = page_csrf(researcher_client, f"/experiments/{experiment_id}")
    form = experiment_form(env_id="HalfCheetah-v5", env_kwargs=json.dumps(options))
    edited = researcher_client.post(f"/experiments/{experiment_id}/edit", data={"csrf_token": token, **form})
    for response in (created, edited):
        assert response.status_code == 422, response.text[:500]
        assert 'id="env_kwargs-error"' in response.text
        assert message in html.unescape(response.text)
    assert count(session_factory, Experiment) == 1
    with session_factory() as session:
        assert session.get(Experiment, experiment_id).env_kwargs == {}


def test_env_options_within_range_are_taken() -> None:
    spec = gymnasium.spec("HalfCheetah-v5")
    assert env_kwargs_problem("HalfCheetah-v5", spec, {"frame_skip": 1000, "reset_noise_scale": 0}) is None
    assert env_kwargs_problem("HalfCheetah-v5", spec, {"frame_skip": 1, "reset_noise_scale": 0.5}) is None


@pytest.mark.parametrize("depth", [900, 5000])
def test_deeply_nested_env_options_are_a_422_not_a_500(
    researcher_client: TestClient, session_factory: sessionmaker[Session], depth: int
) -> None:
    deep = '{"ctrl_cost_weight": ' + "[" * depth + "]" * depth + "}"
    response = post_form(researcher_client, env_kwargs=deep)
    assert response.status_code == 422, response.text
    assert 'id="env_kwargs-error"' in response.text
    assert count(session_factory, Experiment) == 0


@pytest.mark.parametrize(("options", "message"), BAD_OPTIONS)
def test_the_cli_refuses_a_bad_env_option_with_the_form_s_message(
    cli_env: Any, session_factory: sessionmaker[Session], tmp_path: Path, capsys: pytest.CaptureFixture[str],
    options: dict[str, Any], message: str,
) -> None:
    text = yaml.safe_dump({**SPEC, "env_kwargs": options})  # NaN as .nan, 1e300 as 1.0e+300: YAML's numbers
    code, err = create_from_file(tmp_path, text, capsys, suffix=".yaml")
    assert code == 2
    assert message in err, err
    assert count(session_factory, Experiment) == 0


@pytest.mark.parametrize(("depth", "message"), [(200, "must be a number"), (5000, "nested far too deep")])
def test_the_cli_refuses_deeply_nested_options(
    cli_env: Any, session_factory: sessionmaker[Session], tmp_path: Path, capsys: pytest.CaptureFixture[str],
    depth: int, message: str,
) -> None:
    text = json.dumps(SPEC)[:-1] + ', "env_kwargs": {"ctrl_cost_weight": ' + "[" * depth + "]" * depth + "}}"
    code, err = create_from_file(tmp_path, text, capsys)
    assert code == 2 and message in err, err
    assert count(session_factory, Experiment) == 0


def test_the_papers_deepmind_control_walker_can_be_studied(
    researcher_client: TestClient, session_factory: sessionmaker[Session]  # noqa: F811
) -> None:
    experiment_id = create(researcher_client, env_id="dm_control/walker-walk-v0", env_kwargs="{}")
    assert get(session_factory, experiment_id).env_id == "dm_control/walker-walk-v0"
