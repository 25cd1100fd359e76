"""`python -m benchmarks.trainer --quick` runs both sides and prints each figure beside its
baseline and their ratio (no timing assertions: the target lives in docs/benchmarks.md)."""

from __future__ import annotations

import re

from benchmarks import trainer


def test_quick_trainer_benchmark_prints_both_sides_and_their_ratio(capsys) -> None:  # type: ignore[no-untyped-def]
    assert trainer.main(["--quick", "--pace", "60"]) == 0
    out = capsys.readouterr().out
    repeat = re.search(r"repeat 1: plain PPO (\d+) steps/s \((\d+) µs CPU/step\), learned reward (\d+) steps/s "
                       r"\((\d+) µs CPU/step\); ratio ([\d.]+) \((\d+) labels, (\d+) clips, (\d+) retraining rounds", out)
    assert repeat, out
    plain, plain_cpu, learned, learned_cpu, ratio, labels, clips, _rounds = repeat.groups()
    assert int(plain) > 0 and int(learned) > 0 and int(plain_cpu) > 0 and int(learned_cpu) > 0
    assert abs(float(ratio) - int(learned) / int(plain)) < 0.02
    # The learned side really ran the loop: clips were made and the rater labelled them.
    assert int(clips) > 0 and int(labels) > 0
    assert re.search(r"baseline \(SB3 PPO, true reward\): \d+ env steps/s, learner thread \d+ µs CPU per step", out)
    assert re.search(r"ratio \(wall, median of the per-repeat ratios\): [\d.]+ \(target >= 0.9\)", out)
    assert re.search(r"ratio \(learner-thread CPU per step, baseline / learned\): [\d.]+", out)


def test_without_clips_the_learned_run_has_no_queries_and_no_labels(capsys) -> None:  # type: ignore[no-untyped-def]
    assert trainer.main(["--quick", "--without", "clips"]) == 0
    out = capsys.readouterr().out
    # The one clip is the finished policy's video, which the worker renders itself.
    assert re.search(r"\(0 labels, 1 clips, 0 retraining rounds swapped in\)", out), out
    assert "learned-reward run (without clips)" in out
