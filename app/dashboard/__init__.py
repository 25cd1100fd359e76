"""The researcher's live dashboard: its figures (dashboard) and plots, and the pages (routes)."""
