"""Every module of the project imports: a name moved or removed breaks the module that still
imports it at once, even where no fast test reaches that module (one such break reached main)."""

from __future__ import annotations

import importlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("app", "trainer", "research", "benchmarks", "run_settings")


def project_modules() -> list[str]:
    """Dotted names of the packages' modules; `__main__` ones are left out (importing one runs it)."""
    names = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__main__":
                continue
            names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def test_every_module_imports() -> None:
    names = project_modules()
    assert {"app.main", "trainer.worker", "research.synthetic", "benchmarks.learning.grid"} <= set(names)
    broken = {}
    for name in names:
        try:
            importlib.import_module(name)
        except Exception as error:  # any failure, reported below with its module
            broken[name] = f"{type(error).__name__}: {error}"
    assert broken == {}
