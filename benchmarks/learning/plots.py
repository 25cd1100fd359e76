"""The learning benchmark's figures: mean ± standard error over seeds of the true return."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.learning.analysis import condition_order
from benchmarks.learning.grid import condition_label


def learning_curves(runs: Sequence[dict[str, Any]], bin_steps: int) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
    """Per (env, condition): bin centres, mean and SE over seeds of each run's binned return.

    A run's value in a bin is the episode-weighted mean return of the episodes that ended in it.
    """
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for run in runs:
        groups[(run["env"], run["condition"])].append(run)
    curves = {}
    for key, members in groups.items():
        n_bins = max(math.ceil(max(r["rows"][-1]["env_steps"] for r in members) / bin_steps), 1)
        per_run = np.full((len(members), n_bins), np.nan)
        for i, run in enumerate(members):
            sums, counts = np.zeros(n_bins), np.zeros(n_bins)
            for row in run["rows"]:
                if row["episodes"] > 0 and not math.isnan(row["true_return"]):
                    b = min((row["env_steps"] - 1) // bin_steps, n_bins - 1)
                    sums[b] += row["true_return"] * row["episodes"]
                    counts[b] += row["episodes"]
            per_run[i] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
        valid = np.isfinite(per_run)
        n = valid.sum(axis=0)
        mean = np.where(n > 0, np.nansum(per_run, axis=0) / np.maximum(n, 1), np.nan)
        with np.errstate(invalid="ignore"):
            sd = np.array([np.nanstd(per_run[:, b], ddof=1) if n[b] > 1 else np.nan for b in range(n_bins)])
        se = sd / np.sqrt(np.maximum(n, 1))
        centres = (np.arange(n_bins) + 0.5) * bin_steps
        curves[key] = (centres, mean, se, len(members))
    return curves


def env_slug(env_id: str) -> str:
    """An env id as a file name: "dm_control/walker-walk-v0" -> "dm_control-walker-walk-v0"."""
    return env_id.replace("/", "-")


def plot(runs: Sequence[dict[str, Any]], out_dir: Path, *, bin_steps: int) -> list[Path]:
    """learning-<env>.png per env: mean ± SE over seeds of the ground-truth return.

    Runs with a reward-model option (conditions "rating-4+...") go to a second figure,
    learning-<env>-options.png, beside the plain runs of the same n.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = learning_curves(runs, bin_steps)
    cmap = plt.get_cmap("viridis")
    paths = []
    for env in sorted({env for env, _ in curves}):
        conditions = sorted((c for e, c in curves if e == env), key=condition_order)
        ratings = sorted({c.split("+")[0] for c in conditions if c.startswith("rating-")}, key=condition_order)
        options = sorted({c.split("+", 1)[1] for c in conditions if "+" in c})
        figures = [("", [c for c in conditions if "+" not in c])]
        if options:
            with_options = {c.split("+")[0] for c in conditions if "+" in c}
            figures.append(("-options", [c for c in conditions if c.split("+")[0] in with_options]))
        for suffix, shown in figures:
            fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
            for condition in shown:
                x, mean, se, n_runs = curves[(env, condition)]
                if condition.startswith("rating-"):
                    shade = ratings.index(condition.split("+")[0]) / max(len(ratings) - 1, 1)
                    variant = condition.split("+", 1)[1] if "+" in condition else None
                    ls = ["-.", ":", (0, (5, 1))][options.index(variant) % 3] if variant else "-"
                    style = dict(color=cmap(0.05 + 0.85 * shade), lw=1.6, ls=ls)
                elif condition == "preference":
                    style = dict(color="#d62728", lw=2.2, ls="--")
                else:
                    style = dict(color="0.35", lw=2.0, ls=":")
                ok = np.isfinite(mean)
                ax.plot(x[ok], mean[ok], label=f"{condition_label(condition)} ({n_runs})", **style)
                band = ok & np.isfinite(se)
                ax.fill_between(x[band], (mean - se)[band], (mean + se)[band], color=style["color"], alpha=0.15, lw=0)
            title = "reward-model options" if suffix else "ground-truth episode return"
            ax.set_title(f"{env}: {title} (mean ± s.e. over seeds)", fontsize=10)
            ax.set_xlabel("environment steps")
            ax.set_ylabel("true episode return")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7 if suffix else 8, ncol=2 if not suffix else 1, loc="best")
            fig.tight_layout()
            path = out_dir / f"learning-{env_slug(env)}{suffix}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(path)
            plt.close(fig)
            paths.append(path)
    return paths
