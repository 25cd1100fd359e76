"""A trainer run's configuration: one dataclass per part, built from an experiment's database row."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from run_settings.sections import Bounds, RenderConfig, RewardModelConfig, check_bounds

T = TypeVar("T")
QUERY_SELECTIONS = ("disagreement", "entropy", "uniform", "balanced")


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
    return _build(PPOConfig, {**PPO_PRESETS[preset], **overrides})


@dataclass(frozen=True)
class RunConfig:
    """Everything one trainer run needs to know."""

    env_id: str
    env_kwargs: dict[str, Any]
    feedback_kind: str
    """"rating" or "preference": the run's condition."""
    n_classes: int | None
    """Rating classes; None for preference runs."""
    segment_steps: int
    """Steps per segment: from the experiment's seconds ÷ env dt, or given directly."""
    total_steps: int
    """PPO keeps learning after people stop, until this many env steps."""
    queue_size: int = 10
    """Unlabelled queries kept ready per run, so a participant never waits."""
    retrain_every: int = 10
    """Retrain the reward model after this many new labels."""
    retrain_idle_s: float = 30.0
    """...or once the newest untrained label is this old, so a few last labels still count."""
    retrain_blocking: bool = False
    """Wait for each retraining before the next rollout, instead of training in the background
    while PPO goes on: for benchmarks, so that results do not depend on the machine's speed."""
    pool_size: int = 500
    """Newest candidate segments kept in memory for query selection."""
    query_selection: str = "disagreement"
    """"disagreement" (std over members), "entropy" (of the mean predicted class or preference
    distribution) or "uniform"."""
    candidates_multiple: int = 5
    """Disagreement is ranked over up to this many × the queries needed."""
    unsupervised_steps: int = 0
    """Env steps at the start in which PPO learns from a state-entropy reward instead of the
    reward model's, to explore before labels shape it (BPref's unsupervised pre-training,
    trainer.rl.exploration); labels given meanwhile train the reward model, which takes over at
    the first rollout end past these steps. 0: none."""
    seed: int = 0
    checkpoint_dir: Path = Path("./data/checkpoints")
    checkpoint_every: int = 102_400
    """Env steps between checkpoints when no retraining makes one (so a long run resumes near
    where it stopped)."""
    final_video_seconds: float = 10.0
    """Length of the finished policy's video on the researcher's run page."""
    lease_s: float = 120.0
    """A run whose worker has not renewed its lease for this long may be claimed by another."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    reward: RewardModelConfig = field(default_factory=RewardModelConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        check_bounds(self, RUN_BOUNDS, above_zero=("final_video_seconds", "lease_s"))


# RunConfig's own numbers a trainer_config may set; the experiment's fields have the form's bounds.
RUN_BOUNDS: Bounds = {
    "retrain_idle_s": (0.0, 1e9), "pool_size": (1, 100_000), "candidates_multiple": (1, 1_000),
    "unsupervised_steps": (0, 10**12),
    "seed": (0, 2**32 - 1), "checkpoint_every": (1, 10**12), "final_video_seconds": (0.0, 600.0),
    "lease_s": (0.0, 86_400.0),
}  # fmt: skip


def _build(cls: type[T], overrides: dict[str, Any]) -> T:
    """A frozen config dataclass from defaults plus overrides; unknown keys are an error."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(overrides) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} settings: {sorted(unknown)}")
    return cls(**overrides)


def run_config_from_experiment(
    experiment: Any, run: Any, *, segment_steps: int, data_dir: Path
) -> RunConfig:
    """Combine an experiment row, its run and its `trainer_config` JSON into a RunConfig.

    `trainer_config` may hold `ppo` (a `preset` name plus PPOConfig fields; the env's zoo preset
    by default), `reward` and `render` sections and top-level RunConfig fields (e.g.
    `pool_size`); anything it does not name keeps its default.
    """
    extra = dict(experiment.trainer_config or {})
    ppo = ppo_config(experiment.env_id, extra.pop("ppo", {}))
    reward = _build(RewardModelConfig, extra.pop("reward", {}))
    render = _build(RenderConfig, extra.pop("render", {}))
    if experiment.query_selection not in QUERY_SELECTIONS:
        raise ValueError(f"unknown query selection {experiment.query_selection!r}; use one of {QUERY_SELECTIONS}")
    base = dict(
        env_id=experiment.env_id,
        env_kwargs=dict(experiment.env_kwargs or {}),
        feedback_kind=run.feedback_kind,
        n_classes=run.n_classes,
        query_selection=experiment.query_selection,
        segment_steps=segment_steps,
        total_steps=run.total_steps,
        queue_size=experiment.queue_size,
        retrain_every=experiment.retrain_every,
        seed=run.seed,
        checkpoint_dir=data_dir / "checkpoints" / f"run-{run.id}",
        ppo=ppo,
        reward=reward,
        render=render,
    )
    unknown = set(extra) - {f.name for f in dataclasses.fields(RunConfig)}
    if unknown:
        raise ValueError(f"unknown trainer settings: {sorted(unknown)}")
    return RunConfig(**{**base, **extra})
