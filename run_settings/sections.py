"""The sections of a trainer run's settings, one frozen dataclass each: PPO's (with the published
presets it starts from), the reward ensemble's and the clip renderer's; and the range check and
the build from JSON overrides that every section goes through."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, TypeVar

T = TypeVar("T")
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


def build_section(cls: type[T], overrides: dict[str, Any]) -> T:
    """A frozen config dataclass from defaults plus overrides; unknown keys are an error."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(overrides) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} settings: {sorted(unknown)}")
    return cls(**overrides)


@dataclass(frozen=True)
class PPOConfig:
    """stable-baselines3 PPO hyperparameters; `PPO_PRESETS` names published sets of them."""

    n_steps: int = 2048
    """Env steps per rollout, over all envs (SB3's n_steps × n_envs); reward weights are swapped
    and clips queued between rollouts."""
    batch_size: int = 64
    n_epochs: int = 10
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    clip_schedule: str = "constant"
    """"constant", or "linear": from clip_range at the first update down to 0 at the run's last
    step (BPref's PPO)."""
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden layers of the policy and (separately) of the value network."""
    activation: str = "tanh"
    """"tanh" or "relu"."""
    log_std_init: float = 0.0
    ortho_init: bool = True
    use_sde: bool = False
    """Explore with generalised state-dependent noise (SB3's gSDE) instead of noise drawn anew
    at every step: smoother motions, as BPref's PPO explores."""
    sde_sample_freq: int = -1
    """With gSDE, draw new noise weights every this many steps; -1: once per rollout."""
    normalize_observations: bool = False
    """Running mean/std normalisation of what the policy sees (SB3's VecNormalize); the reward
    model and the segments always see the env's own observations."""
    normalize_reward: bool = False
    """Scale the reward PPO learns from by a running std of its discounted return (VecNormalize's
    rule): the env's reward for true-reward runs, r̂ for learned-reward runs."""
    n_envs: int = 8
    """Env copies stepped together in one process (DummyVecEnv); must divide n_steps. The
    rollout stays n_steps over all envs, so updates per env step are as the preset says; what
    more envs save is the policy's per-step inference (docs/benchmarks.md, "Trainer
    throughput")."""
    fused_adam: bool = True
    """torch's fused Adam kernel with SB3's own settings (eps 1e-5): the same update to float
    rounding, in 0.80 of the time per update on CPU (docs/benchmarks.md, "Trainer throughput")."""
    distribution_checks: bool = False
    """torch.distributions' argument checks (`validate_args`) each time the policy builds its
    action distribution: they check and change no number, and cost 6–14 % of a PPO update on
    CPU (docs/benchmarks.md, "Trainer throughput"). Off, a diverged policy is caught at the
    rollout end instead (trainer.rl.ppo.require_finite)."""
    compile_loss: bool = True
    """Run PPO's minibatch loss and its backward pass as one torch.compile'd graph
    (trainer.rl.ppo_update): the same update to float rounding, in about three quarters of the
    time on CPU, after a compile of seconds at the run's first update (docs/benchmarks.md,
    "Trainer throughput"). Off: SB3's own PPO.train."""
    device: str = "cpu"
    """The MLP policy is small: the CPU is faster than a GPU round trip."""
    torch_threads: int = 1

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}, got {self.activation!r}")
        if self.clip_schedule not in CLIP_SCHEDULES:
            raise ValueError(f"clip_schedule must be one of {CLIP_SCHEDULES}, got {self.clip_schedule!r}")
        check_bounds(self, PPO_BOUNDS, above_zero=("learning_rate", "clip_range", "max_grad_norm"))
        if self.n_steps % self.n_envs:
            raise ValueError(f"n_envs must be positive and divide n_steps ({self.n_steps}), got {self.n_envs}")
        object.__setattr__(self, "net_arch", tuple(int(n) for n in self.net_arch))
        if len(self.net_arch) > MAX_LAYERS or not all(1 <= n <= MAX_LAYER_WIDTH for n in self.net_arch):
            most = f"at most {MAX_LAYERS} layers of 1 to {MAX_LAYER_WIDTH} units"
            raise ValueError(f"net_arch must be {most}, got {list(self.net_arch)}")


PPO_BOUNDS: Bounds = {
    "n_steps": (1, 1_000_000), "batch_size": (1, 1_000_000), "n_epochs": (1, 10_000), "learning_rate": (0.0, 1.0),
    "gamma": (0.0, 1.0), "gae_lambda": (0.0, 1.0), "clip_range": (0.0, 10.0), "ent_coef": (0.0, 100.0),
    "vf_coef": (0.0, 100.0), "max_grad_norm": (0.0, 1e6), "log_std_init": (-20.0, 20.0), "n_envs": (1, 256),
    "torch_threads": (1, 256), "sde_sample_freq": (-1, 1_000_000),
}  # fmt: skip
MAX_LAYERS = 16
MAX_LAYER_WIDTH = 4096


ACTIVATIONS = ("tanh", "relu")
CLIP_SCHEDULES = ("constant", "linear")

# rl-baselines3-zoo's tuned PPO hyperparameters for the MuJoCo tasks (hyperparams/ppo.yml, the
# "-v3" entries, which the v5 envs keep the reward of), with its `normalize: true` as
# normalize_observations + normalize_reward; SB3's own defaults as "sb3". The zoo's v3 entries
# are one env each.
_ZOO_256 = dict(net_arch=(256, 256), activation="relu", log_std_init=-2.0, ortho_init=False)
PPO_PRESETS: dict[str, dict[str, Any]] = {
    "sb3": {},
    "zoo-halfcheetah": dict(
        n_steps=512, batch_size=64, n_epochs=20, learning_rate=2.0633e-05, gamma=0.98, gae_lambda=0.92,
        clip_range=0.1, ent_coef=0.000401762, vf_coef=0.58096, max_grad_norm=0.8,
        normalize_observations=True, normalize_reward=True, **_ZOO_256,
    ),
    "zoo-hopper": dict(
        n_steps=512, batch_size=32, n_epochs=5, learning_rate=9.80828e-05, gamma=0.999, gae_lambda=0.99,
        clip_range=0.2, ent_coef=0.00229519, vf_coef=0.835671, max_grad_norm=0.7,
        normalize_observations=True, normalize_reward=True, **_ZOO_256,
    ),
    "zoo-walker2d": dict(
        n_steps=512, batch_size=32, n_epochs=20, learning_rate=5.05041e-05, gamma=0.99, gae_lambda=0.95,
        clip_range=0.1, ent_coef=0.000585045, vf_coef=0.871923, max_grad_norm=1.0,
        normalize_observations=True, normalize_reward=True,
    ),
    # The RbRL paper's DeepMind Control runs take BPref's PrefPPO settings: its walker_walk
    # scripts' 32 envs of 500 steps, minibatch 64, lr 5e-5, GAE λ 0.92, clip 0.4 annealed to 0,
    # no entropy bonus, three layers of 256; its defaults' 20 epochs, gSDE drawn every 4 steps
    # and normalised observations with the reward as it comes (r̂ is bounded by its tanh).
    "bpref-dmc": dict(
        n_steps=16_000, n_envs=32, batch_size=64, n_epochs=20, learning_rate=5e-5, gamma=0.99, gae_lambda=0.92,
        clip_range=0.4, clip_schedule="linear", ent_coef=0.0, net_arch=(256, 256, 256), use_sde=True,
        sde_sample_freq=4, normalize_observations=True, normalize_reward=False,
    ),
    # The zoo's untuned MuJoCo entry (Ant): SB3's defaults with normalisation; Swimmer adds γ.
    "zoo-mujoco": dict(normalize_observations=True, normalize_reward=True),
    "zoo-swimmer": dict(gamma=0.9999, normalize_observations=True, normalize_reward=True),
}
# Each env family's preset: gymnasium's MuJoCo tasks by name, DeepMind Control's by the namespace
# shimmy registers its tasks under (app.environments.DM_CONTROL_PREFIX).
_PRESET_BY_ENV = {
    "HalfCheetah": "zoo-halfcheetah", "Hopper": "zoo-hopper", "Walker2d": "zoo-walker2d", "Swimmer": "zoo-swimmer",
    "dm_control": "bpref-dmc",
}  # fmt: skip


def default_ppo_preset(env_id: str) -> str:
    """The zoo preset for an env id ("HalfCheetah-v5" -> "zoo-halfcheetah"), BPref's for DeepMind
    Control ("dm_control/walker-walk-v0" -> "bpref-dmc"); "zoo-mujoco" otherwise."""
    namespace, slash, _ = env_id.partition("/")
    return _PRESET_BY_ENV.get(namespace if slash else env_id.split("-")[0], "zoo-mujoco")


def ppo_config(env_id: str, overrides: dict[str, Any] | None = None) -> PPOConfig:
    """A PPOConfig from a preset plus overrides: `{"preset": "sb3", "n_envs": 4}`.

    Without "preset" (or with "auto") the env's own zoo preset is taken.
    """
    overrides = dict(overrides or {})
    preset = overrides.pop("preset", "auto")
    if preset == "auto":
        preset = default_ppo_preset(env_id)
    if preset not in PPO_PRESETS:
        raise ValueError(f"unknown PPO preset {preset!r}; use one of {sorted(PPO_PRESETS)} or 'auto'")
    return build_section(PPOConfig, {**PPO_PRESETS[preset], **overrides})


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
