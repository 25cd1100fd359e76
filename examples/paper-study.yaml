# A rating-vs-preference study in the spirit of the human experiments of Rating-Based
# Reinforcement Learning (White et al., AAAI 2024): each participant teaches a Hopper to do
# backflips, once by rating single clips and once by comparing pairs of clips (the PbRL
# baseline), for 30 minutes each, in a balanced order, with a 10-minute break between.
#
#   python -m app experiments create --file examples/paper-study.yaml   # prints the new id
#   python -m app participants add 1 -n 20                            # their links
#   python -m app status 1
#   python -m app export 1 --out study-1/
#
# The fields are those of the experiment form on the researcher's pages (app/experiments/
# forms.py, ExperimentIn); any left out take the form's defaults. JSON works too.

name: Hopper backflip — rating vs preference
env_id: Hopper-v5
# Without this the episode ends as soon as the hopper leaves its upright posture, so it
# could never flip.
env_kwargs:
  terminate_when_unhealthy: false
instructions: |
  The robot is a one-legged **hopper**. Teach it to do a **backflip**: to jump and turn
  over backwards, head first, and land on its foot again.

  - A full backward turn is best, a good start of one (a jump leaning back) is good.
  - Standing still, falling forwards or hopping ahead without turning is bad.
conditions:
  # The number of rating classes is the study's choice: 2 is the simplest to rate, and
  # n_classes up to 10 with labels of your own works the same way (worst first).
  - kind: rating
    n_classes: 2
    class_labels: [bad, good]
  - kind: preference
flow: study
condition_minutes: 30
break_minutes: 10
practice_queries: 3
segment_seconds: 1.5
total_steps: 4000000
# The Hopper's own reward measures hopping forwards, not flipping: it says nothing about
# this task, so the dashboard and the export leave it out.
ground_truth_meaningful: false
