"""The researcher's experiments: their pages (routes); the experiment form (forms), its env and
env options (env_options) and trainer settings (trainer_settings); creating, editing, cloning and
archiving experiments (service), until they start (editable); sample videos (samples) and their
upload checks (uploads); adding participants in a balanced design (balancing) and the rows they
are made of (records); the participant table (roster); the demo (demo); and the overview page's
and `status`'s summaries (overview)."""
