"""What the learning benchmark's runs say: final returns, the summary per condition, the claim, the
class spread, and two sets of runs compared."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


def final_return(rows: Sequence[dict[str, Any]], episodes: int) -> float:
    """Episode-weighted mean true return over the last rollouts in which episodes ended, as few
    as hold at least `episodes` episodes (all of them if fewer). Counting episodes, not
    rollouts, gives runs of 1 env (an episode ends in one rollout of two) and of 8 envs (8
    episodes end together) the same window."""
    with_episodes = [r for r in rows if r["episodes"] > 0 and not math.isnan(r["true_return"])]
    tail: list[dict[str, Any]] = []
    for row in reversed(with_episodes):
        tail.append(row)
        if sum(r["episodes"] for r in tail) >= episodes:
            break
    if not tail:
        return math.nan
    weights = np.array([r["episodes"] for r in tail], dtype=float)
    return float(np.average([r["true_return"] for r in tail], weights=weights))


def _largest_class_share(run: dict[str, Any]) -> float:
    """Share of a rating run's labels in its most frequent class, after its last round."""
    rounds = run.get("rounds") or []
    if not rounds:
        return math.nan
    counts = [int(c) for c in str(rounds[-1]["class_counts"]).split()]
    return max(counts) / sum(counts) if sum(counts) else math.nan


ONE_CLASS_SHARE = 0.9
"""A round "says one thing" when this share or more of its new labels fall in one class."""
CLASS_SPREAD_GOAL = 0.25
"""The class-spread goal (docs/benchmarks.md, "Learning"): at most this share of an env's rating
rounds say one thing."""


def one_class_rounds(run: dict[str, Any]) -> tuple[int, int]:
    """(rounds whose new labels fall ONE_CLASS_SHARE or more in one class, rounds with new labels)
    of a rating run; a round's new labels are the difference of consecutive `class_counts`."""
    previous: np.ndarray | None = None
    one_class = total = 0
    for round_ in run.get("rounds") or []:
        counts = np.array([int(c) for c in str(round_["class_counts"]).split()])
        new = counts - previous if previous is not None else counts
        previous = counts
        if new.sum() <= 0:
            continue
        total += 1
        one_class += int(new.max() >= ONE_CLASS_SHARE * new.sum())
    return one_class, total


def _first_return(rows: Sequence[dict[str, Any]]) -> float:
    first = next((r for r in rows if r["episodes"] > 0 and not math.isnan(r["true_return"])), None)
    return first["true_return"] if first else math.nan


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    array = np.array([v for v in values if not math.isnan(v)], dtype=float)
    if array.size == 0:
        return math.nan, math.nan
    se = float(array.std(ddof=1) / math.sqrt(array.size)) if array.size > 1 else math.nan
    return float(array.mean()), se


def condition_order(condition: str) -> tuple[int, int, str]:
    if condition.startswith("rating-"):
        n = int(condition[len("rating-"):].split("+")[0])
        return (0, n, condition)
    return (1 if condition == "preference" else 2, 0, condition)


def summarize(runs: Sequence[dict[str, Any]], *, episodes: int) -> list[dict[str, Any]]:
    """One row per (env, condition): final return mean ± SE over seeds, vs the ceiling."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for run in runs:
        groups[(run["env"], run["condition"])].append(run)
    start: dict[str, float] = {}
    for env in {e for e, _ in groups}:
        # The first episodes of a run come from the (nearly) untrained policy: the common start.
        firsts = [_first_return(r["rows"]) for r in runs if r["env"] == env]
        start[env] = mean_se(firsts)[0]
    summary = []
    for (env, condition), members in groups.items():
        finals = [final_return(r["rows"], episodes) for r in members]
        mean, se = mean_se(finals)
        last_rows = [r["rows"][-1] for r in members]
        summary.append(
            {
                "env": env,
                "condition": condition,
                "seeds": len(members),
                "final_mean": mean,
                "final_se": se,
                "finals": finals,
                "labels_used": float(np.mean([r["labels_used"] for r in last_rows])),
                "queries_asked": float(np.mean([r["queries_asked"] for r in last_rows])),
                "reward_accuracy": mean_se([r["reward_accuracy"] for r in last_rows])[0],
                "reward_spearman": mean_se([r["reward_spearman"] for r in last_rows])[0],
                "reward_spearman_se": mean_se([r["reward_spearman"] for r in last_rows])[1],
                "largest_class": mean_se([_largest_class_share(r) for r in members])[0]
                if condition.startswith("rating-")
                else math.nan,
                "one_class_rounds": tuple(map(sum, zip(*(one_class_rounds(r) for r in members))))
                if condition.startswith("rating-")
                else (0, 0),
                "wall_s": float(np.mean([r["wall_s"] for r in members])),
                "steps": int(max(r["rows"][-1]["env_steps"] for r in members)),
                "start": start[env],
            }
        )
    for row in summary:
        ceiling = next((s for s in summary if s["env"] == row["env"] and s["condition"] == "true-reward"), None)
        c, c_se = (ceiling["final_mean"], ceiling["final_se"]) if ceiling else (math.nan, math.nan)
        gap = c - row["start"]
        # Only a ceiling that clearly learnt (above the start by two standard errors) is a yardstick.
        row["ceiling_learnt"] = bool(gap > 2 * (c_se if not math.isnan(c_se) else 0.0) and gap > 0)
        row["fraction"] = row["final_mean"] / c if row["ceiling_learnt"] and c > 0 else math.nan
        row["normalized"] = (row["final_mean"] - row["start"]) / gap if row["ceiling_learnt"] else math.nan
    summary.sort(key=lambda s: (s["env"], condition_order(s["condition"])))
    return summary


CLAIM_NORMALIZED = 0.7
"""The claim's bar (docs/benchmarks.md, "Learning"): RbRL at its best n reaches this share of the
true-reward PPO's improvement over the untrained policy, and at least PbRL's final return."""
CLAIM_SEEDS = 3
"""Seeds each of the claim's three conditions needs before it counts as answered over seeds."""


@dataclass(frozen=True)
class Claim:
    """The learning claim on one env, from `summarize`'s rows (all at equal steps and labels)."""

    env: str
    best: str
    """The RbRL condition with the highest mean final return (chosen on these same runs)."""
    best_seeds: int
    normalized: float
    normalized_se: float
    """Over the best condition's seeds, the ceiling and the start held fixed."""
    reaches_bar: bool
    preference_seeds: int
    difference: float
    """Best RbRL's mean final return − PbRL's (nan without PbRL runs)."""
    difference_se: float
    at_least_preference: bool | None
    over_seeds: bool
    """Each of the three conditions (best RbRL, PbRL, the ceiling) has CLAIM_SEEDS seeds or more."""


def learning_claim(summary: Sequence[dict[str, Any]], env: str) -> Claim | None:
    """The claim on `env`, or None where it cannot be asked (no plain RbRL runs, or a ceiling
    that did not clearly learn). RbRL runs with an option (`rating-4+...`) are diagnostics and
    take no part."""
    rows = [s for s in summary if s["env"] == env]
    ratings = [s for s in rows if s["condition"].startswith("rating-") and "+" not in s["condition"]]
    ceiling = next((s for s in rows if s["condition"] == "true-reward"), None)
    if not ratings or ceiling is None or not ceiling["ceiling_learnt"]:
        return None
    best = max(ratings, key=lambda s: s["final_mean"])
    gap = ceiling["final_mean"] - best["start"]
    per_seed = [(f - best["start"]) / gap for f in best["finals"]]
    normalized, normalized_se = mean_se(per_seed)
    preference = next((s for s in rows if s["condition"] == "preference"), None)
    if preference is None:
        difference = difference_se = math.nan
        at_least: bool | None = None
    else:
        difference = best["final_mean"] - preference["final_mean"]
        difference_se = math.hypot(best["final_se"], preference["final_se"])
        at_least = bool(difference >= 0)
    seeds = [best["seeds"], ceiling["seeds"]] + ([preference["seeds"]] if preference else [])
    return Claim(
        env=env, best=best["condition"], best_seeds=best["seeds"], normalized=normalized,
        normalized_se=normalized_se, reaches_bar=bool(normalized >= CLAIM_NORMALIZED),
        preference_seeds=preference["seeds"] if preference else 0, difference=difference,
        difference_se=difference_se, at_least_preference=at_least,
        over_seeds=preference is not None and min(seeds) >= CLAIM_SEEDS,
    )


def compare_at_steps(
    before: Sequence[dict[str, Any]], after: Sequence[dict[str, Any]], *, steps: int, episodes: int,
) -> list[dict[str, Any]]:
    """Final returns at `steps` env steps of the (env, condition)s both sets of runs hold, e.g.
    the same conditions on old and new trainer settings: each run's rows up to `steps` (a longer
    run's first `steps` are a run of that length: nothing in a run depends on its total), mean ±
    s.e. over seeds, and the difference with its standard error."""
    def finals(runs: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[float]]:
        out: dict[tuple[str, str], list[float]] = defaultdict(list)
        for run in runs:
            rows = [r for r in run["rows"] if r["env_steps"] <= steps]
            if rows and rows[-1]["env_steps"] >= steps - 1024:  # reached `steps` (to a rollout or two)
                out[(run["env"], run["condition"])].append(final_return(rows, episodes))
        return out

    old, new = finals(before), finals(after)
    rows = []
    for key in sorted(old.keys() & new.keys(), key=lambda k: (k[0], condition_order(k[1]))):
        (a, a_se), (b, b_se) = mean_se(old[key]), mean_se(new[key])
        diff_se = math.sqrt(a_se**2 + b_se**2) if not (math.isnan(a_se) or math.isnan(b_se)) else math.nan
        rows.append({
            "env": key[0], "condition": key[1], "before": a, "before_se": a_se, "before_seeds": len(old[key]),
            "after": b, "after_se": b_se, "after_seeds": len(new[key]), "difference": b - a,
            "difference_se": diff_se,
            # Within noise: the difference is under two of its standard errors.
            "within_noise": bool(abs(b - a) < 2 * diff_se) if not math.isnan(diff_se) else None,
        })
    return rows
