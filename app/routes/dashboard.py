"""The researcher's live dashboard: per experiment and per run."""

from __future__ import annotations

from fastapi import APIRouter

router = APIRouter()
