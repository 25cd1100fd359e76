"""CSV export: the tables (export) and their downloads (routes)."""
