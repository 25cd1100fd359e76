"""The settings of a trainer run, the one definition the web app and the trainer share.

`run.RunConfig` is everything one run needs to know, built from an experiment's row and its
`trainer_config` JSON by `run.run_config_from_experiment`; its sections (`sections.PPOConfig`,
`RewardModelConfig`, `RenderConfig`) are what that JSON's `ppo`, `reward` and `render` set. The
web app checks an experiment's settings with them when it is made
(app.experiments.trainer_settings); the trainer runs by them.

Plain frozen dataclasses that import nothing of the web app or the trainer, nor torch, MuJoCo or
gymnasium: both sides stand on them, and the web app loads, installs and tests without the trainer.
"""
