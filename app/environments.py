"""Which gymnasium environments a study can use, and how the ones from other packages are made known.

gymnasium's own MuJoCo tasks need nothing. DeepMind Control's (the paper's Walker and Quadruped,
`dm_control/walker-walk-v0`) come through shimmy, whose import registers them; both the experiment
form and the trainer call `register_envs` before they look an id up.
"""

from __future__ import annotations

import os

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
