"""What a grid's runs have done so far, while they train: a line per run in progress with its env
steps, labels, true return so far and the time left at its pace (tqdm's meter), read from the
runs' own folders, so it shows runs trained by other processes too."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm


@dataclass(frozen=True)
class RunProgress:
    name: str
    env_steps: int
    total_steps: int
    labels: int
    label_budget: int
    true_return: float
    """SB3's mean over the last ≤ 100 episodes at the newest row; NaN before any ended."""
    wall_s: float

    @property
    def finished(self) -> bool:
        return self.env_steps >= self.total_steps

    def line(self) -> str:
        shown = "–" if not math.isfinite(self.true_return) else f"{self.true_return:.0f}"
        # A run's first row is its clock's start (its wall_s about 0): no pace to give yet.
        elapsed = self.wall_s if self.wall_s >= 1.0 else 0.0
        return tqdm.format_meter(
            self.env_steps, self.total_steps, elapsed, ncols=150, prefix=self.name, unit=" steps",
            unit_scale=True, postfix=f"labels {self.labels}/{self.label_budget}, return {shown}",
        )


def progress_of(configs: Sequence[Any], run_dir: Callable[[Any], Path], name: Callable[[Any], str]) -> list[RunProgress]:
    """Runs that have started, as far as their folders hold them (research.synthetic.read_run)."""
    from research.synthetic import TRUE_REWARD, read_run

    found = []
    for config in configs:
        result = read_run(config, run_dir(config))
        if result is None or not result.rows:
            continue
        last = result.rows[-1]
        found.append(RunProgress(
            name=name(config), env_steps=last.env_steps, total_steps=config.total_steps,
            labels=0 if config.feedback == TRUE_REWARD else last.queries_asked,
            label_budget=0 if config.feedback == TRUE_REWARD else config.label_budget,
            true_return=last.true_return_last100, wall_s=last.wall_s,
        ))
    return found


def watch(
    configs: Sequence[Any], run_dir: Callable[[Any], Path], name: Callable[[Any], str], *,
    every_s: float, stop: threading.Event, write: Callable[[str], None] = print,
) -> None:
    """Every `every_s` seconds until `stop`, a line per run in progress (started, not finished)
    that has stepped on since its last line."""
    shown: dict[str, int] = {}
    while not stop.wait(every_s):
        for progress in progress_of(configs, run_dir, name):
            if not progress.finished and shown.get(progress.name) != progress.env_steps:
                shown[progress.name] = progress.env_steps
                write(progress.line())
