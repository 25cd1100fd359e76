"""Which gymnasium environments a study can use, how the ones from other packages are made known,
and how one is made and its MuJoCo state read, the same for the trainer, the clips and the exports.

gymnasium's own MuJoCo tasks need nothing. DeepMind Control's (the paper's Walker and Quadruped,
`dm_control/walker-walk-v0`) come through shimmy, whose import registers them; both the experiment
form and the trainer call `register_envs` before they look an id up.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # loaded only where an env is made
    import gymnasium
    import mujoco

DM_CONTROL_PREFIX = "dm_control/"


def is_dm_control(env_id: str) -> bool:
    """A DeepMind Control suite task, as shimmy registers it."""
    return env_id.startswith(DM_CONTROL_PREFIX)


def register_envs() -> None:
    """Register DeepMind Control's tasks with gymnasium (idempotent; without shimmy, none)."""
    # dm_control picks its GL backend when imported: off-screen EGL, unless the user chose.
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import shimmy  # noqa: F401  (its import registers the dm_control/ ids)
    except ImportError:
        return


def is_mujoco_env(env_id: str, entry_point: object) -> bool:
    """True for an env whose clips can be rendered from MuJoCo states: gymnasium's MuJoCo tasks
    and DeepMind Control's (which run on MuJoCo through dm_control)."""
    if is_dm_control(env_id):
        return True
    entry = entry_point if isinstance(entry_point, str) else getattr(entry_point, "__module__", "")
    return "mujoco" in str(entry)


def make_env(env_id: str, env_kwargs: dict[str, Any] | None = None) -> gymnasium.Env:
    """The env as every part of the product sees it: DeepMind Control's named observations
    (a Dict) flattened into one vector, as PPO and the reward model take them."""
    import gymnasium
    from gymnasium.wrappers import FlattenObservation

    if is_dm_control(env_id):
        register_envs()  # not for the others: dm_control's import costs about a second
    env = gymnasium.make(env_id, **(env_kwargs or {}))
    if isinstance(env.observation_space, gymnasium.spaces.Dict):
        env = FlattenObservation(env)
    return env


def mujoco_model_data(env: gymnasium.Env) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The env's raw MuJoCo model and state. gymnasium's tasks hold them as `model` / `data`;
    dm_control's behind its physics (`physics.model.ptr`). Both keep one MjData for the env's life."""
    unwrapped = env.unwrapped
    physics = getattr(unwrapped, "physics", None)
    if physics is not None:
        return physics.model.ptr, physics.data.ptr
    return unwrapped.model, unwrapped.data  # type: ignore[attr-defined]


def segment_steps_for(seconds: float, dt: float) -> int:
    """Steps in a segment of `seconds` of simulated time: 1.5 s is 30 HalfCheetah-v5 steps."""
    return max(1, round(seconds / dt))
