"""Background trainer: PPO on a learned reward, segments, clips and reward-model retraining."""

import os

# MuJoCo picks its GL backend when first imported; off-screen EGL works on llvmpipe
# (no GPU) and on the NVIDIA driver alike. An explicit MUJOCO_GL from the user wins.
os.environ.setdefault("MUJOCO_GL", "egl")
