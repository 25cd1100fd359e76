"""The learning benchmark's section of docs/benchmarks.md: its tables, claim and class-spread lines,
the commands and the machine, between its markers, the notes kept."""

from __future__ import annotations

import math
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.common import md_table
from benchmarks.learning.analysis import (
    CLAIM_NORMALIZED,
    CLAIM_SEEDS,
    CLASS_SPREAD_GOAL,
    Claim,
    ONE_CLASS_SHARE,
    learning_claim,
)
from benchmarks.learning.grid import NO_TERMINATION, Size, condition_label
from benchmarks.learning.plots import env_slug


SECTION_START, SECTION_END = "<!-- learning:start -->", "<!-- learning:end -->"
NOTES_START, NOTES_END = "<!-- learning-notes:start -->", "<!-- learning-notes:end -->"


def claim_text(claim: Claim) -> str:
    """One paragraph: each half of the claim with its figure and whether it is met."""
    best = condition_label(claim.best)
    met = {True: "**met**", False: "**not met**"}
    text = (
        f"**The claim** (RbRL at its best n reaches ≥ {CLAIM_NORMALIZED} of PPO-on-true-reward's improvement "
        "over the untrained policy, and at least PbRL's final return, at equal steps and labels): "
        f"the best n on these runs is {best} ({claim.best_seeds} seed{'s' if claim.best_seeds != 1 else ''}), "
        f"normalized {format_pm(claim.normalized, claim.normalized_se, 2)}: {met[claim.reaches_bar]}; "
    )
    if claim.at_least_preference is None:
        text += "no PbRL runs to compare with."
    else:
        if math.isnan(claim.difference_se):
            noise = "no standard error: a side has one seed"
        elif abs(claim.difference) > 2 * claim.difference_se:
            noise = "beyond two standard errors"
        else:
            noise = "within two standard errors"
        text += (
            f"against PbRL ({claim.preference_seeds} seed{'s' if claim.preference_seeds != 1 else ''}), "
            f"{best} − PbRL = {format_pm(claim.difference, claim.difference_se)} ({noise}): "
            f"{met[claim.at_least_preference]}."
        )
    if claim.over_seeds:
        text += f" Every condition it names has {CLAIM_SEEDS} seeds or more: answered over seeds."
    else:
        text += f" Not answered over seeds yet: it needs {CLAIM_SEEDS} seeds of each condition it names."
    return text


def class_spread_text(summary: Sequence[dict[str, Any]], env: str) -> str | None:
    """The class-spread goal on `env` over its plain rating runs, or None without any."""
    counts = [s["one_class_rounds"] for s in summary if s["env"] == env
              and s["condition"].startswith("rating-") and "+" not in s["condition"]]
    one, total = (sum(c[0] for c in counts), sum(c[1] for c in counts))
    if not total:
        return None
    met = "**met**" if one <= CLASS_SPREAD_GOAL * total else "**not met**"
    return (
        f"**Class spread** (at most {CLASS_SPREAD_GOAL:.0%} of the rating rounds put {ONE_CLASS_SHARE:.0%} or more "
        f"of their new labels in one class): {one} of {total} rounds ({one / total:.0%}): {met}."
    )


def machine_info() -> dict[str, Any]:
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
        torch_version = torch.__version__
    except Exception:  # pragma: no cover - torch is a dependency
        gpu, torch_version = "unknown", "unknown"
    return {"cpu": cpu, "cores": os.cpu_count(), "gpu": gpu, "python": platform.python_version(), "torch": torch_version}


def format_percent(value: float) -> str:
    return "–" if value is None or math.isnan(value) else f"{100 * value:.0f}%"


def format_pm(mean: float, se: float, digits: int = 0) -> str:
    """"mean ± se", or "mean" alone (one seed), or "–" (no value)."""
    if mean is None or math.isnan(mean):
        return "–"
    return format_number(mean, digits) + (f" ± {format_number(se, digits)}" if se is not None and not math.isnan(se) else "")


def format_number(value: float, digits: int = 0) -> str:
    return "–" if value is None or math.isnan(value) else f"{value:,.{digits}f}"


def comparison_table(rows: Sequence[dict[str, Any]], *, steps: int) -> str:
    headers = ["env", "condition", f"before, at {steps:,} steps", "seeds", "after", "seeds",
               "after − before", "within 2 s.e."]
    body = [
        [r["env"], condition_label(r["condition"]), format_pm(r["before"], r["before_se"]), r["before_seeds"],
         format_pm(r["after"], r["after_se"]), r["after_seeds"], format_pm(r["difference"], r["difference_se"]),
         {True: "yes", False: "no", None: "–"}[r["within_noise"]]]
        for r in rows
    ]
    return md_table(headers, body, align="llrrrrrl")


def markdown_section(
    summary: Sequence[dict[str, Any]],
    *,
    commands: Sequence[str],
    size: Size | None,
    machine_line: str,
    images: Sequence[Path],
    markdown_path: Path,
    notes: str,
    terminate: bool,
) -> str:
    lines = [SECTION_START, ""]
    lines += [
        "The paper's synthetic experiment (§5) run through the product: each learned-reward run is a run of "
        "the worker (`trainer.worker`: its query selection, clip process, retraining and checkpoints) on a "
        "SQLite database of its own, whose queries an oracle teacher answers as a participant through the web "
        "app's own labelling service (`research.synthetic.run_synthetic`; ratings bin the true segment return "
        "over `research.teachers.DEFAULT_RANGES`; preferences pick the larger true return). Every condition has "
        "the same label budget and schedule (a preference label is one pair of 50-step segments), the same PPO "
        "steps and the same PPO settings (each env's preset: rl-baselines3-zoo's for gymnasium's tasks, BPref's, "
        "the paper's, for DeepMind Control's; `run_settings.sections.PPO_PRESETS`), "
        "against PPO on the env's own reward (the ceiling). At each rollout end the learner waits until the "
        "teacher has given what the schedule allows by then, and for the retraining those labels start, so the "
        "labels come at the same env steps on any machine. The clip process renders every query's clip as for "
        "people, at 64×64 and 5 frames a second (`ORACLE_RENDER`; runs started before 2026-12-19 20:00 UTC "
        "rendered the default 256×256 at 20): the teacher reads true returns, so the size changes no label, "
        "only the time the clips take from the learner.",
        "",
        "Commands that produced the files (a new run's line gives its wall time and the machine's 1-minute load "
        "average; later ones added runs with `--merge`, and this file's git history keeps the lines of earlier parts):",
        "",
        "```",
        *commands,
        "```",
        "",
    ]
    if size is not None:
        lines += [
            f"- Size: {', '.join(sorted({s['env'] for s in summary}))}; {size.seeds} seeds; {size.steps:,} PPO env "
            "steps per run (each env's PPO preset, `run_settings.sections.default_ppo_preset`; an env's table gives its "
            "runs' own steps); "
            f"label budget {size.label_budget} ({size.labels_per_round} per round, first round at "
            f"{size.first_feedback:,} steps, then every {size.feedback_every:,}); the worker's default "
            "reward ensemble (`RewardModelConfig`), retrained once per round. "
            "The paper trains 4 M steps with 1,000–2,000 labels.",
        ]
    if not terminate and any(s["env"] in NO_TERMINATION for s in summary):
        lines.append(
            "- Walker2d-v5 and Hopper-v5 run with `terminate_when_unhealthy=False` in every condition (fixed "
            "1,000-step episodes, like the paper's DeepMind Control tasks): a learned reward cannot lean on the "
            "episode's length, and the true return still pays the healthy bonus only while upright."
        )
    lines += [
        "- Final return: episode-weighted mean ground-truth return over each run's last rollouts in which "
        "episodes ended, as few as hold "
        + (f"{size.final_episodes} " if size is not None else "")
        + "episodes, "
        "then mean ± standard error over seeds. *Fraction of ceiling* is final ÷ the true-reward PPO's final; "
        "*normalized* is (final − start) ÷ (ceiling − start), start being the mean return of the first episodes "
        "of all the env's runs (the untrained policy), which is fairer where returns are negative. Reward-model accuracy is on the training labels "
        "after the last round; *largest class* is the share of a rating run's labels in its most frequent "
        "class (class imbalance); *one-class rounds* counts the rounds, over all seeds, whose new labels fall "
        f"{ONE_CLASS_SHARE:.0%} or more in one class; Spearman (mean ± s.e. over seeds) is predicted vs true return of up to 500 "
        "unlabelled pool segments after the last round: held-out reward-model quality.",
        machine_line,
        "",
    ]
    for env in sorted({s["env"] for s in summary}):
        steps = sorted({s["steps"] for s in summary if s["env"] == env})
        lines += [
            f"### {env}",
            "",
            # Envs may run to different sizes (the Size line gives the command's default).
            f"Env steps per run: {' or '.join(f'{n:,}' for n in steps)}.",
            "",
            "| condition | seeds | final return | per seed | fraction of ceiling | normalized | labels used | "
            "largest class | one-class rounds | reward acc. | Spearman | wall time / run |",
            "| :--- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for s in (s for s in summary if s["env"] == env):
            one, rounds = s["one_class_rounds"]
            lines.append(
                f"| {condition_label(s['condition'])} | {s['seeds']} | {format_pm(s['final_mean'], s['final_se'])} "
                f"| {' · '.join(format_number(f) for f in s['finals'])} "
                f"| {format_number(s['fraction'], 2)} | {format_number(s['normalized'], 2)} | {format_number(s['labels_used'])} "
                f"| {format_percent(s['largest_class'])} | {f'{one} of {rounds}' if rounds else '–'} "
                f"| {format_number(s['reward_accuracy'], 2)} "
                f"| {format_pm(s['reward_spearman'], s['reward_spearman_se'], 2)} | {format_number(s['wall_s'])} s |"
            )
        ceiling = next((s for s in summary if s["env"] == env and s["condition"] == "true-reward"), None)
        if ceiling is not None and not ceiling["ceiling_learnt"]:
            lines += [
                "",
                f"PPO on the true reward ended at {format_number(ceiling['final_mean'])} ± {format_number(ceiling['final_se'])} from a "
                f"start of {format_number(ceiling['start'])}: not clearly above it (two standard errors), so no fraction of "
                "the ceiling is given.",
            ]
        claim = learning_claim(summary, env)
        if claim is not None:
            lines += ["", claim_text(claim)]
        spread = class_spread_text(summary, env)
        if spread:
            lines += ["", spread]
        lines.append("")
        for image in (p for p in images if p.name in (f"learning-{env_slug(env)}.png", f"learning-{env_slug(env)}-options.png")):
            rel = os.path.relpath(image, markdown_path.parent)
            what = "with reward-model options" if image.stem.endswith("-options") else "learning curves"
            lines += [f"![{env} {what}]({rel})", ""]
    lines += [NOTES_START, notes.strip("\n"), NOTES_END, "", SECTION_END]
    return "\n".join(lines) + "\n"


def existing_commands(path: Path | None) -> list[str]:
    """The command lines in the code block of the existing section (for --merge and --replot)."""
    if path is None or not path.exists():
        return []
    text = path.read_text()
    start, end = text.find(SECTION_START), text.find(SECTION_END)
    if start < 0 or end < start:
        return []
    body = text[start:end].split("```")
    return [line for line in body[1].splitlines() if line.strip()] if len(body) >= 3 else []


def machine_line(machine: dict[str, Any], jobs: int) -> str:
    """The section's line on the machine that ran the benchmark (`machine_info`)."""
    return (
        f"- Machine: {machine['cpu']}, {machine['cores']} cores, GPU: {machine['gpu']}; Python {machine['python']}, "
        f"torch {machine['torch']}; {jobs} job(s) in parallel, 1 torch thread each; other work shared the "
        "machine (see the load averages above)."
    )


def existing_machine_line(path: Path | None) -> str | None:
    """The Machine line of the existing section: --replot keeps it, since the machine that
    replots is not the one that ran (a line edited by hand, for runs from several machines,
    stays as written)."""
    if path is None or not path.exists():
        return None
    text = path.read_text()
    start, end = text.find(SECTION_START), text.find(NOTES_START)
    return next((line for line in text[start:end].splitlines() if line.startswith("- Machine:")), None)


def existing_notes(path: Path) -> str:
    if not path.exists():
        return ""
    text = path.read_text()
    start, end = text.find(NOTES_START), text.find(NOTES_END)
    if start < 0 or end < start:
        return ""
    return text[start + len(NOTES_START) : end].strip("\n")


def update_markdown(path: Path, section: str) -> None:
    """Replace what lies between the learning markers (or append `## Learning` and them).

    The `## Learning` heading stays outside the markers, so a tool that rewrites another
    `## ` section up to the next heading never takes the start marker with it. Nothing else
    in the file changes.
    """
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    start, end = text.find(SECTION_START), text.find(SECTION_END)
    if start >= 0 and end > start:
        text = text[:start] + section.rstrip("\n") + text[end + len(SECTION_END) :]
    else:
        text = text.rstrip("\n") + "\n\n## Learning\n\n" + section
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text if text.endswith("\n") else text + "\n")
    tmp.replace(path)
