"""The dashboard's plots: matplotlib figures rendered to SVG text.

matplotlib is imported inside the functions, so the web app starts without it and pays its
import only when a researcher first opens a dashboard. Figures are made with
`matplotlib.figure.Figure` on the Agg backend, never through pyplot: no global figure
state, nothing to close. A lock serialises rendering, since matplotlib is not thread-safe
and FastAPI runs sync routes on a thread pool.
"""

from __future__ import annotations

import io
import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from app.vocabulary import MetricName

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from app.dashboard.service import AssignmentRate, ClassCount

_lock = threading.Lock()

# Text stays text (small, searchable, in the page's fonts); fixed ids and no date, so the same
# data gives the same bytes.
_RC = {
    "svg.fonttype": "none",
    "svg.hashsalt": "rbrl-dashboard",
    "font.size": 9,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "figure.facecolor": "white",
}
COLORS = ["#1f4fd1", "#d1591f", "#2e8b57", "#8b2e8b", "#b8860b", "#4b5563"]


def _figure(width: float = 6.0, height: float = 3.0) -> Figure:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    # Fixed margins: a layout engine would double the rendering time.
    figure = Figure(figsize=(width, height))
    figure.subplots_adjust(left=0.8 / width, right=1 - 0.2 / width, bottom=0.55 / height, top=1 - 0.4 / height)
    return figure


def _svg(figure: Figure) -> str:
    buffer = io.StringIO()
    figure.savefig(buffer, format="svg", metadata={"Date": None})
    return buffer.getvalue()


def _render(draw: Any, *args: Any, width: float = 6.0, height: float = 3.0) -> str:
    import matplotlib

    with _lock, matplotlib.rc_context(_RC):
        figure = _figure(width, height)
        draw(figure, *args)
        return _svg(figure)


def _empty(ax: Axes, text: str = "no data yet") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="#6b7280")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.grid(False)


def bars(labels: Sequence[str], counts: Sequence[int], *, title: str, ylabel: str = "labels") -> str:
    """A bar per category, its count written on top (empty categories show 0)."""

    def draw(figure: Figure) -> None:
        ax = figure.add_subplot()
        ax.set_title(title)
        total = sum(counts)
        if not labels:
            _empty(ax)
            return
        positions = range(len(labels))
        drawn = ax.bar(positions, counts, color=COLORS[0])
        ax.bar_label(
            drawn, labels=[f"{n}\n{100 * n / total:.0f}%" if total else "0" for n in counts], padding=2
        )
        ax.set_xticks(list(positions), list(labels))
        ax.set_ylabel(ylabel)
        ax.set_ylim(0, max(1, max(counts)) * 1.3)
        ax.grid(axis="x", visible=False)

    return _render(draw)


def class_distribution(classes: Sequence[ClassCount]) -> str:
    """Ratings per class, worst class first."""
    return bars([c.label for c in classes], [c.count for c in classes], title="Ratings per class")


def preference_distribution(answers: dict[str, int]) -> str:
    from app.dashboard.service import PREFERENCE_TITLES

    return bars(
        [PREFERENCE_TITLES.get(k, k) for k in answers], list(answers.values()), title="Preference answers"
    )


def _line(ax: Axes, points: Sequence[tuple[int, float]], *, label: str, color: str) -> None:
    if not points:
        _empty(ax, f"no {label} yet")
        return
    steps, values = zip(*points)
    ax.plot(steps, values, color=color, marker="." if len(points) < 50 else None, linewidth=1.5)
    ax.set_ylabel(label)


def _steps_axis(ax: Axes) -> None:
    from matplotlib.ticker import EngFormatter

    ax.set_xlabel("env steps")
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))


def reward_model(series: dict[str, list[tuple[int, float]]]) -> str:
    """Reward-model accuracy, loss and labels used, against the run's env steps."""

    def draw(figure: Figure) -> None:
        axes = figure.subplots(3, 1, sharex=True)
        figure.suptitle("Reward model")
        figure.subplots_adjust(hspace=0.25)
        panels = [
            (MetricName.REWARD_ACCURACY, "accuracy"), (MetricName.REWARD_LOSS, "loss"),
            (MetricName.LABELS_USED, "labels used"),
        ]
        for ax, (name, label), color in zip(axes, panels, COLORS):
            _line(ax, series.get(name, []), label=label, color=color)
        if series.get(MetricName.REWARD_ACCURACY):
            axes[0].set_ylim(-0.02, 1.02)
        _steps_axis(axes[-1])

    return _render(draw, height=4.8)


def true_return(points: Sequence[tuple[int, float]]) -> str:
    """The environment's own episode return (ground truth) against env steps."""

    def draw(figure: Figure) -> None:
        ax = figure.add_subplot()
        ax.set_title("Ground-truth episode return")
        _line(ax, points, label="episode return", color=COLORS[2])
        _steps_axis(ax)

    return _render(draw)


def labels_per_minute(rates: Sequence[AssignmentRate]) -> str:
    """Grouped bars: each participant's labels per minute in each condition."""

    def draw(figure: Figure) -> None:
        ax = figure.add_subplot()
        ax.set_title("Labels per minute")
        started = [r for r in rates if r.per_minute is not None]
        if not started:
            _empty(ax, "nobody has started labelling yet")
            return
        codes = list(dict.fromkeys(r.participant_code for r in started))
        conditions = list(dict.fromkeys(r.condition for r in started))
        width = 0.8 / len(conditions)
        for i, condition in enumerate(conditions):
            values = {r.participant_code: r.per_minute for r in started if r.condition == condition}
            xs = [j + (i - (len(conditions) - 1) / 2) * width for j, code in enumerate(codes) if code in values]
            ys = [values[code] for code in codes if code in values]
            ax.bar(xs, ys, width=width, label=condition, color=COLORS[i % len(COLORS)])
        if len(codes) > 8:
            ax.set_xticks(range(len(codes)), codes, rotation=45, ha="right")
            figure.subplots_adjust(bottom=0.3)
        else:
            ax.set_xticks(range(len(codes)), codes)
        ax.set_ylim(bottom=0)  # rates are never negative, even when every bar is 0
        ax.set_ylabel("labels / minute")
        ax.grid(axis="x", visible=False)
        ax.legend(frameon=False)

    return _render(draw, width=max(6.0, 0.45 * len({r.participant_code for r in rates}) + 2))
