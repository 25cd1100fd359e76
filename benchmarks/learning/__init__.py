"""The learning benchmark: RbRL vs PbRL with synthetic teachers, against PPO on the true reward.

    python -m benchmarks.learning [--quick] [--envs ...] [--seeds 3] [--steps N] [--jobs 2]

The paper's synthetic experiment (White et al. 2024, §5) sized for a 2-core machine: for each
env, RbRL with n ∈ {2, 3, 4, 5, 6} rating classes and PbRL, all with the same label budget and
feedback schedule (a preference label is one pair) and the same PPO steps and hyperparameters,
plus PPO on the env's own reward as the ceiling; several seeds each. Runs go to `--jobs`
processes with one torch thread each (research.synthetic.run_synthetic does one run).

Writes, under `--out` (default docs/):
  learning-runs.csv    ground-truth episode return vs env steps, one row per rollout per run;
  learning-rounds.csv  one row per feedback round (labels, reward-model accuracy, class counts);
  learning-<env>.png   mean ± standard error over seeds per condition;
and the `## Learning` section of `--markdown` (default docs/benchmarks.md), between the
`<!-- learning:start -->` and `<!-- learning:end -->` markers; text between
`<!-- learning-notes:start -->` and `<!-- learning-notes:end -->` in it is kept.

`--quick` is a smoke size (one env, two conditions, one seed, a few thousand steps) that writes
under data/learning-quick/ unless `--out` says otherwise, and no markdown unless asked.
`--replot` rebuilds the figures and table from an existing learning-runs.csv; `--merge` keeps
the runs already there and runs only the missing ones (to resume, or to add conditions such as
`--reward-option class_balance=inverse_frequency`, which reruns each RbRL n with that
RewardModelConfig field changed). `--take DIR` puts the runs of another `--out` folder (runs
made in parts, or on another machine) into `--out`'s CSVs, replacing runs of the same env,
condition and seed only with `--retire PREFIX`, which keeps the replaced rows in
`PREFIX-runs.csv` and `PREFIX-rounds.csv`; then it rebuilds as `--replot` does.
"""
