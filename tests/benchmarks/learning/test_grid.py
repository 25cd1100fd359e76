"""The learning grid's runs: what each condition is given."""

from __future__ import annotations

import dataclasses

from benchmarks.learning.grid import DEFAULT_SIZE, build_configs


def test_the_papers_walker_runs_explore_for_bprefs_32000_steps_before_their_first_queries() -> None:
    size = dataclasses.replace(DEFAULT_SIZE, envs=("dm_control/walker-walk-v0", "HalfCheetah-v5"), seeds=1)
    configs = build_configs(size, terminate=False)
    by_env: dict[str, dict[str, tuple[int, int]]] = {}
    for config in configs:
        explore = int(config.run.get("unsupervised_steps", 0))
        by_env.setdefault(config.env_id, {})[config.condition] = (explore, config.first_feedback_steps)
    walker = by_env["dm_control/walker-walk-v0"]
    # PPO on the true reward is BPref's PPO baseline: no exploration phase, no queries.
    assert walker.pop("true-reward") == (0, DEFAULT_SIZE.first_feedback)
    assert set(walker) == {"preference", "rating-2", "rating-3", "rating-4", "rating-5", "rating-6"}
    assert set(walker.values()) == {(32_000, 32_000)}
    # The MuJoCo tasks' committed rows ran without one; they keep their schedule.
    assert set(by_env["HalfCheetah-v5"].values()) == {(0, DEFAULT_SIZE.first_feedback)}
