"""CSV export of labels, timings, questionnaires: one file per table, or a zip of all."""

from __future__ import annotations

from fastapi import APIRouter

router = APIRouter()
