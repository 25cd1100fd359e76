"""Clip and sample videos: who may see which, and serving them (clips, routes)."""
