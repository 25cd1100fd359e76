"""The RL core the worker uses: envs, segments, the reward ensemble and its losses, query
selection, the learned-reward wrapper for PPO, PPO itself, and off-screen rendering.

Nothing here knows about the database or the web app."""
