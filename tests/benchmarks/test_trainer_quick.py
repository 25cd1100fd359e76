"""`python -m benchmarks.trainer --quick` runs every side and prints each figure beside its
baselines and their ratios (no timing assertions: the targets live in docs/benchmarks.md)."""

from __future__ import annotations

import re

import pytest

from benchmarks import trainer

pytestmark = pytest.mark.slow


def test_quick_trainer_benchmark_prints_every_side_and_both_ratios(capsys) -> None:  # type: ignore[no-untyped-def]
    assert trainer.main(["--quick", "--pace", "60", "--n-envs", "4"]) == 0
    out = capsys.readouterr().out
    repeat = re.search(r"repeat 1: plain PPO 1 env (\d+) steps/s, 4 envs (\d+); learned reward 4 envs (\d+) "
                       r"\((\d+) µs learner CPU/step, plain 4 envs (\d+)\); ratios ([\d.]+) and ([\d.]+) "
                       r"\((\d+) labels, (\d+) clips, (\d+) retraining rounds swapped in; the rater found no clip ready "
                       r"(\d+) times after its first minute\)", out)
    assert repeat, out
    one, same, learned, learned_cpu, same_cpu, to_one, to_same, labels, clips, _rounds, _waits = repeat.groups()
    assert min(int(one), int(same), int(learned), int(learned_cpu), int(same_cpu)) > 0
    assert abs(float(to_one) - int(learned) / int(one)) < 0.02
    assert abs(float(to_same) - int(learned) / int(same)) < 0.02
    # The learned side really ran the loop: clips were made and the rater labelled them.
    assert int(clips) > 0 and int(labels) > 0
    assert re.search(r"baseline \(SB3 PPO, true reward, 1 env\): +\d+ env steps/s", out)
    assert re.search(r"baseline \(SB3 PPO, true reward, 4 envs\): \d+ env steps/s, learner thread \d+ µs", out)
    assert re.search(r"ratio to 1 env \(wall, median of the per-repeat ratios\): [\d.]+ \(target >= 1.6\)", out)
    assert re.search(r"ratio to 4 envs \(wall, median of the per-repeat ratios\): [\d.]+ \(target >= 1.0\)", out)
    assert re.search(r"asks that found no clip ready after the rater's first minute: \d+ \(per repeat; target 0\)", out)


def test_the_learned_run_trains_with_the_envs_and_the_update_it_was_given(capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from trainer import worker

    seen: list[int] = []
    compiled: list[bool] = []
    original, original_ppo = worker.make_vec_env, worker.make_ppo

    def counting(*args, **kwargs):  # type: ignore[no-untyped-def]
        seen.append(kwargs["n_envs"])
        return original(*args, **kwargs)

    def recording(env, config, **kwargs):  # type: ignore[no-untyped-def]
        compiled.append(config.compile_loss)
        return original_ppo(env, config, **kwargs)

    monkeypatch.setattr(worker, "make_vec_env", counting)
    monkeypatch.setattr(worker, "make_ppo", recording)
    # Only the learned run is under test (the quick test above runs the baselines for real).
    monkeypatch.setattr(trainer, "_plain_ppo", lambda steps, seed, n_envs: trainer.Rate(100.0, 1000.0))
    assert trainer.main(["--quick", "--without", "clips", "--without", "compiled-loss", "--n-envs", "2"]) == 0
    out = capsys.readouterr().out
    assert seen == [2]
    assert compiled == [False]  # --without compiled-loss: SB3's own update in the learned run
    # The one clip is the finished policy's video, which the worker renders itself.
    assert re.search(r"\(0 labels, 1 clips, 0 retraining rounds swapped in;", out), out
    assert "learned-reward run, 2 envs (without clips, compiled-loss)" in out


def test_update_timing_compares_sb3_as_it_is_with_the_workers_settings(capsys) -> None:  # type: ignore[no-untyped-def]
    assert trainer.main(["--updates", "1", "--n-envs", "2"]) == 0
    out = capsys.readouterr().out
    line = out.split("ratio to SB3 as it is): ", 1)[1].strip()
    sides = [re.fullmatch(r"(.+) (\d+) ms \(([\d.]+)\)", part).groups() for part in line.split("; ")]  # type: ignore[union-attr]
    assert [name for name, _, _ in sides] == list(trainer.UPDATE_SIDES), out
    base = int(sides[0][1])
    assert base > 0 and float(sides[0][2]) == 1.0
    for _, ms, ratio in sides[1:]:
        assert int(ms) > 0 and abs(float(ratio) - int(ms) / base) < 0.05


def test_the_plain_baseline_is_sb3_as_it_is_after_a_learned_run_in_the_same_process(torch_defaults) -> None:  # type: ignore[no-untyped-def]
    """The worker turns torch's distribution checks off process-wide; the next plain SB3 run of
    the benchmark (same process) must not inherit that, or its baseline would be faster than SB3."""
    import torch
    from stable_baselines3 import PPO

    from run_settings.sections import PPOConfig, ppo_config
    from trainer.rl.ppo import ppo_class, use_torch_settings

    use_torch_settings(PPOConfig())  # as train_run leaves the process
    trainer._plain_ppo(steps=1024, seed=0, n_envs=1)
    assert torch.distributions.Distribution._validate_args is True
    # and its update is SB3's own PPO.train, not the worker's compiled one
    assert ppo_class(ppo_config("HalfCheetah-v5", trainer.PLAIN_SB3)) is PPO


def test_every_other_repeat_runs_the_sides_in_reverse_so_drift_favours_none(capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # The runs themselves stand in (the quick test above runs them for real): what is under test
    # is the order of the sides and that each repeat's ratio pairs that repeat's runs.
    calls: list[str] = []

    def plain(steps: int, seed: int, n_envs: int) -> trainer.Rate:
        calls.append(f"plain {n_envs}")
        return trainer.Rate(100.0 * (seed + 1) * (1 if n_envs == 1 else 2), 1000.0)

    def learned(steps: int, seed: int, pace: float, n_envs: int, without: frozenset[str],
                render: dict[str, int] | None) -> trainer.LearnedRun:
        calls.append("learned")
        return trainer.LearnedRun(trainer.Rate(300.0 * (seed + 1), 900.0), labels=1, clips=1, rounds=0, waits=0)

    monkeypatch.setattr(trainer, "_plain_ppo", plain)
    monkeypatch.setattr(trainer, "_learned", learned)
    assert trainer.main(["--repeats", "3", "--n-envs", "4"]) == 0
    assert calls == ["plain 1", "plain 4", "learned", "learned", "plain 4", "plain 1", "plain 1", "plain 4", "learned"]
    out = capsys.readouterr().out
    assert out.count("ratios 3.00 and 1.50") == 3  # each repeat's learned run against its own baselines
