"""CHECKPOINT_STORE and CHECKPOINT_KEEP: typed, defaulting to checkpoints any host can resume."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from app.models import CheckpointStore
from app.settings import Settings


def test_checkpoints_go_to_the_database_unless_told_otherwise(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CHECKPOINT_STORE", raising=False)
    monkeypatch.delenv("CHECKPOINT_KEEP", raising=False)
    settings = Settings()
    assert settings.checkpoint_store is CheckpointStore.database and settings.checkpoint_keep == 3
    monkeypatch.setenv("CHECKPOINT_STORE", "directory")
    monkeypatch.setenv("CHECKPOINT_KEEP", "5")
    settings = Settings()
    assert settings.checkpoint_store is CheckpointStore.directory and settings.checkpoint_keep == 5


@pytest.mark.parametrize(("name", "value"), [("CHECKPOINT_STORE", "s3"), ("CHECKPOINT_KEEP", "0")])
def test_a_bad_checkpoint_setting_is_refused_naming_it(monkeypatch: pytest.MonkeyPatch, name: str, value: str) -> None:
    monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError, match=name.lower()):
        Settings()
