"""The sections of a trainer run's settings: the reward ensemble's and the clip renderer's, and
the range check every section's numbers go through."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

# field -> (least, most): the range a config's number must lie in.
Bounds = dict[str, tuple[float, float]]


def _show(number: float) -> str:
    return f"{int(number):,}" if float(number).is_integer() else f"{number:g}"


def check_bounds(config: Any, bounds: Bounds, *, above_zero: tuple[str, ...] = ()) -> None:
    """ValueError naming the first field of `config` outside its bounds: NaN and infinity are
    outside every one, and `above_zero` fields must be more than their least of 0. None passes."""
    for name, (least, most) in bounds.items():
        value = getattr(config, name)
        if value is None:
            continue
        finite = isinstance(value, int) or math.isfinite(value)  # a huge int overflows isfinite
        low_ok = value > least if name in above_zero else value >= least
        if not (finite and low_ok and value <= most):
            span = f"above {_show(least)} and at most" if name in above_zero else f"from {_show(least)} to"
            what = "a whole number" if isinstance(most, int) else "a finite number"
            raise ValueError(f"{name} must be {what} {span} {_show(most)}, got {value!r}")


@dataclass(frozen=True)
class RewardModelConfig:
    """Hyper-parameters of the reward ensemble and its training."""

    n_members: int = 3
    """Ensemble size; disagreement between members drives query selection."""
    hidden_size: int = 256
    """Width of each hidden layer."""
    n_hidden_layers: int = 3
    """Number of hidden layers of each member's MLP."""
    lr: float = 3e-4
    """Adam learning rate."""
    batch_size: int = 128
    """Labels (segments or pairs) per minibatch; also the batch rating boundaries are fitted to."""
    epochs: int = 50
    """Most epochs over all labels in one retraining round."""
    target_accuracy: float = 0.97
    """Stop a round early once training-label accuracy reaches this (as BPref does); above 1: never."""
    gamma: float = 1.0
    """Discount of rewards within a segment return; 1 sums them (the authors' code)."""
    k: float = 30.0
    """Sharpness of the rating class probabilities Q."""
    class_balance: str = "none"
    """Against skewed ratings (the paper's open problem): "none", "inverse_frequency" (weight
    each label's loss by 1 / its class's share) or "balanced_sampling" (draw minibatches with
    every class equally likely)."""
    replay_size: int | None = 512
    """Most labels per epoch in a round that has old labels: all labels new since the last
    round, topped up with a fresh random sample of the older ones each epoch. Keeps a round's
    cost from growing with the study (all 2,000 labels every epoch took 10 s of CPU a round).
    None: every epoch goes over all labels, as in the authors' code."""

    def __post_init__(self) -> None:
        check_bounds(self, REWARD_BOUNDS, above_zero=("lr", "k"))


REWARD_BOUNDS: Bounds = {
    "n_members": (1, 100), "hidden_size": (1, 4096), "n_hidden_layers": (0, 16), "lr": (0.0, 1.0),
    "batch_size": (1, 100_000), "epochs": (1, 10_000), "target_accuracy": (0.0, 2.0), "gamma": (0.0, 1.0),
    "k": (0.0, 10_000.0), "replay_size": (1, 10_000_000),
}  # fmt: skip


@dataclass(frozen=True)
class RenderConfig:
    """How clips are rendered.

    The defaults are chosen so a clip renders and encodes at least 5x faster than real
    time on one CPU core through llvmpipe (docs/benchmarks.md, "Clip pipeline"; one frame
    of each setting is in docs/render-settings/): no shadows and no multisampling. On a
    GPU host, or for nicer clips at about half the speed, set e.g. shadow_size=1024 and
    msaa_samples=4 in an experiment's trainer_config "render" section.

    ``shadow_size`` is the shadow-map side in pixels (0 turns shadows off); on
    llvmpipe shadows dominate the cost (HalfCheetah 256x256, one renderer: about
    50 frames/s at 1024, 33 at 2048, 13 at MuJoCo's default 4096, 125 with none).

    ``msaa_samples``: thin limbs alias and shimmer in motion without it, and 4x costs
    about 1.6x per frame on llvmpipe (82 -> 50 frames/s at 256x256 with 1024 shadows).
    llvmpipe gives the same image for 2, 4 and 8 (it appears to support 4x only); 0
    turns multisampling off.

    Width and height must be even: H.264 in yuv420p subsamples chroma by 2.
    """

    width: int = 256
    height: int = 256
    shadow_size: int = 0
    reflections: bool = False
    msaa_samples: int = 0
    max_fps: float = 30.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0 or self.width % 2 or self.height % 2:
            raise ValueError(f"width and height must be positive and even, got {self.width}x{self.height}")
        if self.shadow_size < 0:
            raise ValueError(f"shadow_size must be >= 0, got {self.shadow_size}")
        if self.msaa_samples < 0:
            raise ValueError(f"msaa_samples must be >= 0, got {self.msaa_samples}")
        if not self.max_fps > 0:
            raise ValueError(f"max_fps must be > 0, got {self.max_fps}")
        check_bounds(self, RENDER_BOUNDS, above_zero=("max_fps",))


RENDER_BOUNDS: Bounds = {
    "width": (16, 2048), "height": (16, 2048), "shadow_size": (0, 8192), "msaa_samples": (0, 16), "max_fps": (0.0, 240.0),
}  # fmt: skip
