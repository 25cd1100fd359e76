"""The researcher's experiments: their pages (routes), the changes a researcher makes
(researcher), runs and participants and the demo (experiments), per-experiment trainer
settings, and the overview page's and `status`'s summaries (overview)."""
