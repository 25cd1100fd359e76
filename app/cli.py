"""`python -m app.cli`: script a study from the shell (the same services the web pages use).

    python -m app.cli experiments create --file experiment.json
    python -m app.cli experiments list
    python -m app.cli participants add 1 -n 20
    python -m app.cli participants list 1
    python -m app.cli runs list
    python -m app.cli export 1 --out study-1/
"""

from __future__ import annotations

import argparse
import json
import random
import sys
from pathlib import Path

from pydantic import ValidationError
from sqlalchemy import select

from app.db import make_engine, make_session_factory
from app.errors import ServiceError
from app.models import Experiment, Run, utcnow
from app.services import researcher
from app.settings import Settings, get_settings


def _print_rows(rows: list[dict]) -> None:
    """Tab-separated with a header, so the output pastes into a spreadsheet or `cut`."""
    if not rows:
        return
    print("\t".join(rows[0]))
    for row in rows:
        print("\t".join("" if v is None else str(v) for v in row.values()))


def experiments_create(settings: Settings, session, args: argparse.Namespace) -> int:  # type: ignore[no-untyped-def]
    data = researcher.ExperimentIn.model_validate(json.loads(Path(args.file).read_text(encoding="utf-8")))
    researcher.check_env_id(data.env_id)
    experiment = researcher.create_experiment(session, data=data)
    print(experiment.id)
    return 0


def experiments_list(settings: Settings, session, args: argparse.Namespace) -> int:  # type: ignore[no-untyped-def]
    rows = [
        {"id": e.id, "name": e.name, "env_id": e.env_id, "flow": e.flow,
         "conditions": ", ".join(c["kind"] + (f"-{c['n_classes']}" if c.get("n_classes") else "") for c in e.conditions),
         "started_at": e.started_at.isoformat() if e.started_at else None, "archived": e.archived}
        for e in session.scalars(select(Experiment).order_by(Experiment.id))
    ]
    _print_rows(rows)
    return 0


def participants_add(settings: Settings, session, args: argparse.Namespace) -> int:  # type: ignore[no-untyped-def]
    experiment = researcher.get_experiment(session, args.experiment)
    added = researcher.add_participants(session, experiment=experiment, n=args.n, rng=random.Random(args.seed))
    _print_rows([{"code": p.code, "url": f"{settings.base_url}/p/{p.token}"} for p in added])
    return 0


def participants_list(settings: Settings, session, args: argparse.Namespace) -> int:  # type: ignore[no-untyped-def]
    experiment = researcher.get_experiment(session, args.experiment)
    rows = researcher.participant_rows(session, experiment=experiment, now=utcnow())
    _print_rows([
        {"code": r.participant.code, "url": f"{settings.base_url}/p/{r.participant.token}", "stage": r.stage,
         "order": " > ".join(c.name for c in r.conditions),
         "labels": " / ".join(str(c.labels) for c in r.conditions)}
        for r in rows
    ])
    return 0


def export(settings: Settings, session, args: argparse.Namespace) -> int:  # type: ignore[no-untyped-def]
    """Every table as a CSV file in a folder, streamed as the web export is."""
    from app.services import export as export_service

    export_service.check_export(session, experiment_id=args.experiment)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for table in export_service.TABLES:
        with (out / f"{table}.csv").open("wb") as f:
            for chunk in export_service.iter_csv(session, experiment_id=args.experiment, table=table):
                f.write(chunk)
        print(out / f"{table}.csv")
    return 0


def runs_list(settings: Settings, session, args: argparse.Namespace) -> int:  # type: ignore[no-untyped-def]
    _print_rows([
        {"id": r.id, "experiment": r.experiment_id, "condition": r.feedback_kind, "status": r.status,
         "env_steps": r.env_steps, "total_steps": r.total_steps, "worker": r.worker_id}
        for r in session.scalars(select(Run).order_by(Run.id))
    ])
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m app.cli", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    groups = parser.add_subparsers(dest="group", required=True)

    experiments = groups.add_parser("experiments").add_subparsers(dest="command", required=True)
    create = experiments.add_parser("create", help="create an experiment from a JSON file (the form's fields)")
    create.add_argument("--file", required=True)
    create.set_defaults(handler=experiments_create)
    experiments.add_parser("list").set_defaults(handler=experiments_list)

    participants = groups.add_parser("participants").add_subparsers(dest="command", required=True)
    add = participants.add_parser("add", help="add N participants with balanced condition orders")
    add.add_argument("experiment", type=int)
    add.add_argument("-n", type=int, required=True)
    add.add_argument("--seed", type=int, default=None, help="for reproducible condition orders")
    add.set_defaults(handler=participants_add)
    plist = participants.add_parser("list")
    plist.add_argument("experiment", type=int)
    plist.set_defaults(handler=participants_list)

    exporter = groups.add_parser("export", help="write every table of an experiment as CSV files")
    exporter.add_argument("experiment", type=int)
    exporter.add_argument("--out", required=True, help="folder to write labels.csv, participants.csv, ...")
    exporter.set_defaults(handler=export)

    runs = groups.add_parser("runs").add_subparsers(dest="command", required=True)
    runs.add_parser("list").set_defaults(handler=runs_list)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    settings = get_settings()
    engine = make_engine(settings.database_url, sqlite_busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    try:
        with make_session_factory(engine)() as session:
            return int(args.handler(settings, session, args))
    except (ServiceError, researcher.FormErrors) as exc:
        print(f"error: {getattr(exc, 'message', exc)}", file=sys.stderr)
        return 2
    except ValidationError as exc:
        print(f"error: invalid experiment file:\n{exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:  # unreadable file, bad JSON, unknown env id
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        engine.dispose()


if __name__ == "__main__":
    raise SystemExit(main())
