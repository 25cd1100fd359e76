"""Fixtures of the experiment tests: the command line pointed at the test database."""

from __future__ import annotations

from typing import Any

import pytest


@pytest.fixture
def cli_env(settings: Any, monkeypatch: pytest.MonkeyPatch) -> Any:
    monkeypatch.setenv("DATABASE_URL", settings.database_url)
    return settings
