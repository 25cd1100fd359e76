"""`python -m app ...` (or `python -m app.cli ...`): script a study from the shell, through the
same service functions as the researcher's web pages.

    python -m app experiments create --file examples/paper-study.yaml
    python -m app experiments list
    python -m app participants add 1 -n 20 [--json]
    python -m app participants list 1 [--json]
    python -m app status [1] [--json]
    python -m app export 1 --out study-1/
    python -m app export dataset 1 [--conditions rating-4,preference] --out study-1-dataset/
    python -m app runs list
    python -m app runs pause 3   (resume, stop)
    python -m app researchers add NAME [--password-stdin]   (list, disable, enable, reset-password)
    python -m app enrolment open 1 --cap 50 --completion-code C1A2B3   (show, close, reopen)

An experiment file is YAML (JSON is YAML too) with the fields of the web form; see
examples/paper-study.yaml. Tables are tab-separated with a header row; `--json` prints JSON
instead. Bad input (a malformed file, a field that does not validate, an unknown experiment)
is an error message on stderr and exit status 2, and nothing is stored; a database that
cannot be used is exit status 1.
"""

from __future__ import annotations

import argparse
import getpass
import json
import random
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.exc import OperationalError, ProgrammingError
from sqlalchemy.orm import Session

from app.accounts import service as accounts
from app.conditions import parse_conditions
from app.db import make_engine, make_session_factory
from app.enrolment import service as enrolment
from app.errors import ServiceError
from app.experiments import balancing, env_options, forms, overview, roster
from app.experiments.service import all_experiments, create_experiment, get_experiment
from app.models import Experiment, Run, utcnow
from app.participants import capacity
from app.runs import service as run_control
from app.settings import Settings, get_settings

# The first words `python -m app` hands on to this module.
COMMANDS = ("experiments", "participants", "runs", "status", "export", "researchers", "enrolment")

Handler = Callable[[Settings, Session, argparse.Namespace], int]


class InputError(Exception):
    """Input from the command line or a file that cannot be used; nothing was stored."""


# --- output ---------------------------------------------------------------------------------


def _print_rows(rows: list[dict[str, Any]]) -> None:
    """Tab-separated with a header, so the output pastes into a spreadsheet or `cut`."""
    if not rows:
        return
    print("\t".join(rows[0]))
    for row in rows:
        print("\t".join("" if v is None else str(v) for v in row.values()))


def _print_json(value: Any) -> None:
    print(json.dumps(value, ensure_ascii=False, indent=2))


# --- experiment files -----------------------------------------------------------------------


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, except that a key given twice is an error, not a silent overwrite."""


def _mapping_without_duplicates(loader: _UniqueKeyLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    loader.flatten_mapping(node)
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            hash(key)
        except TypeError:
            continue  # construct_mapping below says "found unhashable key"
        if key in seen:
            mark = key_node.start_mark
            raise yaml.constructor.ConstructorError(
                None, None, f"the key {key!r} is given twice (line {mark.line + 1})", mark
            )
        seen.add(key)
    return loader.construct_mapping(node, deep=True)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping_without_duplicates)


def _validation_message(path: str, exc: ValidationError) -> str:
    lines = [f"invalid experiment file {path}:"]
    for error in exc.errors():
        where = ".".join(str(part) for part in error["loc"]) or "(the whole file)"
        lines.append(f"  {where}: {str(error['msg']).removeprefix('Value error, ')}")
    return "\n".join(lines)


def load_experiment_file(path: str) -> forms.ExperimentIn:
    """An experiment file (YAML or JSON), validated as the web form validates; InputError if not."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {path}: {exc}") from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader: plain data only
    except yaml.YAMLError as exc:
        raise InputError(f"{path} is not valid YAML: {exc}") from None
    except RecursionError:  # PyYAML builds nested values by recursion
        raise InputError(f"{path} is nested far too deep to be an experiment file") from None
    if data is None:
        raise InputError(f"{path} is empty; it needs the experiment's fields (name: ..., env_id: ..., conditions: ...)")
    if not isinstance(data, dict):
        what = "a list" if isinstance(data, list) else f"the single value {data!r}"
        raise InputError(f"{path} must be a mapping of the experiment's fields (name: ..., env_id: ...), not {what}")
    try:
        experiment = forms.ExperimentIn.model_validate(data)
    except ValidationError as exc:
        raise InputError(_validation_message(path, exc)) from None
    try:
        env_options.check_env(experiment.env_id, experiment.env_kwargs)
    except ValueError as exc:
        raise InputError(f"invalid experiment file {path}: {exc}") from None
    return experiment


# --- commands -------------------------------------------------------------------------------


def experiments_create(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    data = load_experiment_file(args.file)  # every check before anything is stored
    experiment = create_experiment(session, data=data)
    if args.json:
        _print_json({"id": experiment.id, "name": experiment.name})
    else:
        print(experiment.id)
    return 0


def experiments_list(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    rows = [
        {"id": e.id, "name": e.name, "env_id": e.env_id, "flow": e.flow,
         "conditions": ", ".join(c.name for c in parse_conditions(e.conditions)),
         "started_at": e.started_at.isoformat() if e.started_at else None, "archived": e.archived}
        for e in all_experiments(session)
    ]  # fmt: skip
    _print_table(rows, as_json=args.json)
    return 0


def participants_add(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    experiment = get_experiment(session, args.experiment)
    added = balancing.add_participants(session, experiment=experiment, n=args.n, rng=random.Random(args.seed))
    rows = [{"code": p.code, "url": f"{settings.base_url}/p/{p.token}"} for p in added]
    _print_table(rows, as_json=args.json)
    return 0


def participants_list(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    experiment = get_experiment(session, args.experiment)
    rows = roster.participant_rows(session, experiment=experiment, now=utcnow())
    if args.json:
        _print_json([
            {"code": r.participant.code, "url": f"{settings.base_url}/p/{r.participant.token}", "stage": r.stage,
             "order": [c.name for c in r.conditions], "labels": r.labels_by_condition,
             "conditions": [
                 {"name": c.name, "state": c.state.value, "labels": c.labels, "skipped": c.skipped}
                 for c in r.conditions
             ]}
            for r in rows
        ])  # fmt: skip
        return 0
    _print_rows([
        {"code": r.participant.code, "url": f"{settings.base_url}/p/{r.participant.token}", "stage": r.stage,
         "order": " > ".join(c.name for c in r.conditions),
         "labels": " / ".join(str(c.labels) for c in r.conditions)}
        for r in rows
    ])  # fmt: skip
    return 0


def _status_json(status: overview.StudyStatus) -> dict[str, Any]:
    e = status.experiment
    return {
        "experiment": e.id, "name": e.name, "env_id": e.env_id, "archived": e.archived,
        "started_at": e.started_at.isoformat() if e.started_at else None,
        "participants": status.participants, "stages": dict(status.stages), "runs": status.runs,
        "labels": status.labels, "labels_by_condition": status.labels_by_condition,
        **_capacity_json(status.capacity),
    }  # fmt: skip


def _capacity_json(c: capacity.Capacity) -> dict[str, Any]:
    return {
        "workers": [{"id": w.worker_id, "alive": w.alive, "run": w.run_id, "seen_at": w.seen_at.isoformat()}
                    for w in c.workers],
        "workers_alive": c.alive, "training": c.training,
        "labelling": [p.participant_code for p in c.labelling], "waiting": [p.participant_code for p in c.waiting],
        "warning": c.warning,
    }  # fmt: skip


def _workers_line(c: capacity.Capacity) -> str:
    alive = [w for w in c.workers if w.alive]
    doing = [f"{w.worker_id} {'run ' + str(w.run_id) if w.run_id is not None else 'polling'}" for w in alive]
    return f"{len(alive)} alive" + (": " + " · ".join(doing) if doing else "")


def _counts(counts: Sequence[tuple[str, int]]) -> str:
    shown = [f"{name} {n}" for name, n in counts if n]
    return ": " + " · ".join(shown) if shown else ""


def status(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    """Per experiment (one, or every one not archived): participants by stage, runs by status, labels."""
    if args.experiment is not None:
        experiments = [get_experiment(session, args.experiment)]
    else:
        experiments = list(
            session.scalars(select(Experiment).where(Experiment.archived.is_(False)).order_by(Experiment.id))
        )
    now = utcnow()
    run_control.release_orphans(session, now=now)  # a dead worker's run does not read "running"
    statuses = [overview.study_status(session, experiment=e, now=now) for e in experiments]
    held = run_control.held_runs(session, now=now)
    if args.json:
        held_json = [{"worker": h.worker_id, "run": h.run_id, "status": h.status, "experiment": h.experiment_id,
                      "experiment_name": h.experiment_name, "archived": h.archived} for h in held]  # fmt: skip
        _print_json([{**_status_json(s), "held_runs": held_json} for s in statuses])
        return 0
    for i, s in enumerate(statuses):
        e = s.experiment
        if i:
            print()
        print(f"experiment {e.id}: {e.name} ({e.env_id}, {e.flow} flow{', archived' if e.archived else ''})")
        print(f"  participants  {s.participants}{_counts(s.stages)}")
        print(f"  runs          {sum(s.runs.values())}{_counts(list(s.runs.items()))}")
        print(f"  labels        {s.labels}{_counts(list(s.labels_by_condition.items()))}")
        c = s.capacity
        print(f"  workers       {_workers_line(c)}")
        print(f"  training      {'runs ' + ', '.join(map(str, c.training)) if c.training else 'none of its runs'}")
        print(f"  labelling     {len(c.labelling)}, waiting for clips {len(c.waiting)}")
        if c.warning:
            print(f"  WARNING       {c.warning}")
    # Every run a worker holds, of any experiment: an archived one's too.
    if held:
        if statuses:
            print()
        print(f"workers hold {len(held)} run{'s' if len(held) != 1 else ''}:")
        for h in held:
            print(f"  {h.describe()}")
    return 0


def _experiment_id(text: str | None) -> int:
    if text is None:
        raise InputError("`export dataset` needs the experiment's id: export dataset EXPERIMENT --out DIR")
    try:
        return int(text)
    except ValueError:
        raise InputError(f"not an experiment id: {text!r}") from None


def export(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    """Every table as a CSV file in a folder, streamed as the web export is, all as of one moment;
    or, as `export dataset EXPERIMENT`, the study as datasets (export_dataset)."""
    from app.export import tables as export_tables

    if args.experiment == "dataset":
        return export_dataset(session, args)
    if args.dataset_experiment is not None or args.conditions is not None:
        raise InputError("a second id and --conditions go with `export dataset EXPERIMENT` only")
    args.experiment = _experiment_id(args.experiment)
    export_tables.check_export(session, experiment_id=args.experiment)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot make the folder {out}: {exc}") from None
    now = utcnow()
    for table in export_tables.TABLES:
        with (out / f"{table}.csv").open("wb") as f:
            for chunk in export_tables.iter_csv(session, experiment_id=args.experiment, table=table, now=now):
                f.write(chunk)
        print(out / f"{table}.csv")
    # The experiment page's export log says who took the data: from the shell, the login user.
    accounts.record_export(
        session, experiment_id=args.experiment, researcher_id=None,
        what=f"all tables, shell ({_login_name()})", now=now,
    )
    return 0


def export_dataset(session: Session, args: argparse.Namespace) -> int:
    """The labels as a Hugging Face dataset and the segments as a Minari dataset (docs/datasets.md)."""
    from app.export import feedback_dataset

    experiment_id = _experiment_id(args.dataset_experiment)
    feedback_dataset.require_libraries()  # before the folder is made
    conditions = [c.strip() for c in args.conditions.split(",") if c.strip()] if args.conditions else None
    now = utcnow()
    written = feedback_dataset.write_dataset(
        session, experiment_id=experiment_id, out=Path(args.out), conditions=conditions, now=now
    )
    print(f"{written.labels} labels, {written.episodes} segments")
    print(written.out / "README.md")
    print(written.out / feedback_dataset.PARQUET)
    print(written.out / feedback_dataset.MINARI_DIR / written.minari_id)
    accounts.record_export(
        session, experiment_id=experiment_id, researcher_id=None, what=f"dataset, shell ({_login_name()})", now=now
    )
    return 0


def _login_name() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):  # no user name in the environment or the password database
        return "unknown user"


def runs_list(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    run_control.release_orphans(session)
    _print_rows([
        {"id": r.id, "experiment": r.experiment_id, "archived": r.experiment.archived, "condition": r.feedback_kind,
         "status": r.status, "requested": r.requested, "env_steps": r.env_steps, "total_steps": r.total_steps,
         "worker": r.worker_id}
        for r in session.scalars(select(Run).order_by(Run.id))
    ])  # fmt: skip
    return 0


def runs_control(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    """`runs pause|resume|stop RUN`: as the experiment page's buttons (app.runs.service)."""
    run = run_control.get_run(session, args.run)
    action = {"pause": run_control.pause, "resume": run_control.resume, "stop": run_control.stop}[args.command]
    action(session, run=run)
    print(f"run {run.id}: {run_control.state(run)}")
    return 0


def _read_password(args: argparse.Namespace) -> str:
    """The new password: the first line of stdin (--password-stdin), else asked twice on the terminal."""
    if args.password_stdin:
        password = sys.stdin.readline().rstrip("\r\n")
    else:
        if not sys.stdin.isatty():
            raise InputError("no terminal to ask for the password on: pipe it in with --password-stdin")
        password = getpass.getpass("New password: ")
        if getpass.getpass("Repeat it: ") != password:
            raise InputError("the two passwords differ; nothing was changed")
    accounts.check_password(password)
    return password


def researchers_add(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    accounts.check_username(args.name)  # before asking for a password
    account = accounts.create_account(session, username=args.name, password=_read_password(args))
    print(f"researcher account {account.username!r} created")
    return 0


def researchers_list(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    rows = [
        {"username": r.username, "created_at": r.created_at.isoformat(),
         "disabled_at": r.disabled_at.isoformat() if r.disabled_at else None, "live_sessions": r.live_sessions,
         "last_seen_at": r.last_seen_at.isoformat() if r.last_seen_at else None}
        for r in accounts.account_rows(session, policy=accounts.SessionPolicy.from_settings(settings), now=utcnow())
    ]  # fmt: skip
    _print_table(rows, as_json=args.json)
    return 0


def researchers_disable(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    account = accounts.get_account(session, args.name)
    ended = accounts.set_disabled(session, account=account, disabled=True, now=utcnow())
    print(f"researcher account {account.username!r} disabled; {ended} session(s) ended")
    return 0


def researchers_enable(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    account = accounts.get_account(session, args.name)
    accounts.set_disabled(session, account=account, disabled=False, now=utcnow())
    print(f"researcher account {account.username!r} enabled")
    return 0


def researchers_reset_password(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    account = accounts.get_account(session, args.name)
    ended = accounts.change_password(session, account=account, password=_read_password(args), now=utcnow())
    print(f"password of {account.username!r} changed; {ended} session(s) ended")
    return 0


# --- arguments ------------------------------------------------------------------------------


def _json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _link_row(settings: Settings, link: Any) -> dict[str, Any]:
    return {
        "url": enrolment.join_url(settings.base_url, link), "open": link.is_open, "enrolled": link.enrolled,
        "cap": link.cap, "platform": link.platform, "parameters": ",".join(link.parameters),
        "completion_url": link.completion_url,
        "completion_code": link.completion_code, "declined_code": link.declined_code,
        "failed_check_code": link.failed_check_code, "full_code": link.full_code,
        "max_wait_minutes": link.max_wait_minutes,
    }  # fmt: skip


def _print_table(rows: list[dict[str, Any]], *, as_json: bool) -> None:
    """Rows as JSON (--json) or as tab-separated lines with a header."""
    if as_json:
        _print_json(rows)
    else:
        _print_rows(rows)


def _print_link(settings: Settings, link: Any, as_json: bool) -> None:
    row = _link_row(settings, link)
    if as_json:
        _print_json({**row, "parameters": list(link.parameters)})
    else:
        _print_rows([row])


def enrolment_open(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    """Open the experiment's enrolment link, or change its settings: what is not given stays as
    it was (for a new link: Prolific's parameters and completion URL)."""
    experiment = get_experiment(session, args.experiment)
    values = dict(enrolment.link_panel(session, experiment=experiment, base_url=settings.base_url).values)
    if args.platform is not None:
        values["platform"] = "" if args.platform == "other" else args.platform
    if args.platform in enrolment.PLATFORMS:
        values["parameters"] = ",".join(enrolment.PLATFORMS[args.platform])
        if args.platform != "prolific" and values["completion_url"] == enrolment.PROLIFIC_COMPLETION_URL:
            values["completion_url"] = ""
    given = {"cap": args.cap, "parameters": args.params, "completion_url": args.completion_url,
             "completion_code": args.completion_code, "declined_code": args.declined_code,
             "failed_check_code": args.failed_check_code, "full_code": args.full_code,
             "max_wait_minutes": args.max_wait_minutes}  # fmt: skip
    values.update({k: str(v) for k, v in given.items() if v is not None})
    link = enrolment.open_link(session, experiment=experiment, data=enrolment.parse_link(values), now=utcnow())
    _print_link(settings, link, args.json)
    return 0


def enrolment_set_open(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    experiment = get_experiment(session, args.experiment)
    link = enrolment.set_open(session, experiment=experiment, is_open=args.command == "reopen", now=utcnow())
    _print_link(settings, link, args.json)
    return 0


def enrolment_show(settings: Settings, session: Session, args: argparse.Namespace) -> int:
    experiment = get_experiment(session, args.experiment)
    link = enrolment.get_link(session, experiment_id=experiment.id)
    if link is None:
        raise InputError(f"experiment {experiment.id} has no enrolment link; `enrolment open {experiment.id} --cap N` makes one")
    _print_link(settings, link, args.json)
    return 0


def _parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    groups = parser.add_subparsers(dest="group", required=True)

    experiments = groups.add_parser("experiments", help="create and list experiments").add_subparsers(
        dest="command", required=True
    )
    create = experiments.add_parser("create", help="create an experiment from a YAML (or JSON) file of the form's fields")
    create.add_argument("--file", required=True, help="e.g. examples/paper-study.yaml")
    create.add_argument("--json", action="store_true", help='print {"id": ..., "name": ...} instead of the id')
    create.set_defaults(handler=experiments_create)
    elist = experiments.add_parser("list")
    _json_flag(elist)
    elist.set_defaults(handler=experiments_list)

    participants = groups.add_parser("participants", help="add participants, list them with their links").add_subparsers(
        dest="command", required=True
    )
    add = participants.add_parser("add", help="add N participants with balanced condition orders; prints their links")
    add.add_argument("experiment", type=int)
    add.add_argument("-n", type=int, required=True)
    add.add_argument("--seed", type=int, default=None, help="for reproducible condition orders")
    _json_flag(add)
    add.set_defaults(handler=participants_add)
    plist = participants.add_parser("list", help="every participant: link, stage, condition order, labels")
    plist.add_argument("experiment", type=int)
    _json_flag(plist)
    plist.set_defaults(handler=participants_list)

    stat = groups.add_parser("status", help="participants by stage, runs by status, labels so far")
    stat.add_argument("experiment", type=int, nargs="?", help="one experiment (default: every one not archived)")
    _json_flag(stat)
    stat.set_defaults(handler=status)

    exporter = groups.add_parser(
        "export", help="write every table of an experiment as CSV files, or (`export dataset ID`) as datasets",
        usage="%(prog)s [-h] EXPERIMENT --out DIR | dataset EXPERIMENT [--conditions C,...] --out DIR",
    )  # fmt: skip
    exporter.add_argument("experiment", help="the experiment's id, or `dataset` and then the id")
    exporter.add_argument("dataset_experiment", nargs="?", metavar="EXPERIMENT", help="after `dataset`: the id")
    exporter.add_argument("--conditions", help="dataset only: condition names, comma-separated (default: all)")
    exporter.add_argument("--out", required=True, help="folder to write labels.csv, sessions.csv, ... or the dataset")
    exporter.set_defaults(handler=export)

    runs = groups.add_parser("runs", help="list, pause, resume and stop trainer runs").add_subparsers(
        dest="command", required=True
    )
    runs.add_parser("list").set_defaults(handler=runs_list)
    for name, text in (
        ("pause", "pause a run: its worker checkpoints and lets it go at the next rollout end"),
        ("resume", "resume a paused run from its newest checkpoint"),
        ("stop", "stop a run for good (a running one after a last checkpoint)"),
    ):
        control = runs.add_parser(name, help=text)
        control.add_argument("run", type=int)
        control.set_defaults(handler=runs_control)

    people = groups.add_parser("researchers", help="named researcher accounts").add_subparsers(
        dest="command", required=True
    )
    for name, handler, text, asks in (
        ("add", researchers_add, "a new account (asks for its password)", True),
        ("reset-password", researchers_reset_password, "a new password; the account's sessions end", True),
        ("disable", researchers_disable, "the account can no longer log in; its sessions end", False),
        ("enable", researchers_enable, "a disabled account may log in again", False),
    ):
        command = people.add_parser(name, help=text)
        command.add_argument("name")
        if asks:
            command.add_argument(
                "--password-stdin", action="store_true", help="read the password from the first line of stdin"
            )
        command.set_defaults(handler=handler)
    rlist = people.add_parser("list", help="every account: created, disabled, live sessions, last request")
    _json_flag(rlist)
    rlist.set_defaults(handler=researchers_list)

    links = groups.add_parser("enrolment", help="an experiment's self-enrolment link for recruiting platforms").add_subparsers(
        dest="command", required=True
    )
    opener = links.add_parser("open", help="open the link, or change its settings; prints it")
    opener.add_argument("experiment", type=int)
    opener.add_argument("--cap", type=int, help="participants at most (needed for a new link)")
    opener.add_argument(
        "--platform", choices=["prolific", "mturk", "other"],
        help="its URL parameters; prolific also checks the ids (24 hex characters, any case) (default: prolific; "
             "other: your own --params)",
    )  # fmt: skip
    opener.add_argument("--params", help="URL parameter names, comma-separated, the participant's id first")
    opener.add_argument("--completion-url", help='where the last page sends people; "{code}" becomes their code')
    opener.add_argument("--completion-code")
    opener.add_argument("--declined-code", help="the code for who declines consent")
    opener.add_argument("--failed-check-code", help="the code for who fails the attention checks")
    opener.add_argument("--full-code", help="the code for who waits too long for clips (the study is full right now)")
    opener.add_argument("--max-wait-minutes", help="the longest wait for clips before a first label (default 10)")
    _json_flag(opener)
    opener.set_defaults(handler=enrolment_open)
    for name, text in (("close", "nobody new can join (who joined can come back)"), ("reopen", "open it again")):
        command = links.add_parser(name, help=text)
        command.add_argument("experiment", type=int)
        _json_flag(command)
        command.set_defaults(handler=enrolment_set_open)
    show = links.add_parser("show", help="the link, its state and its settings")
    show.add_argument("experiment", type=int)
    _json_flag(show)
    show.set_defaults(handler=enrolment_show)
    return parser


def main(argv: list[str] | None = None, *, prog: str = "python -m app.cli") -> int:
    args = _parser(prog).parse_args(argv)
    settings = get_settings()
    engine = make_engine(settings.database_url, sqlite_busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    handler: Handler = args.handler
    try:
        with make_session_factory(engine)() as session:
            return int(handler(settings, session, args))
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (ServiceError, forms.FormErrors) as exc:
        print(f"error: {getattr(exc, 'message', exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. the export's folder filled up
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except (OperationalError, ProgrammingError) as exc:
        # Unreachable, locked, or not migrated yet (no tables): not the input's fault.
        print(
            f"error: the database cannot be used ({exc.orig}); is DATABASE_URL right, and has "
            "`python -m app migrate` been run?",
            file=sys.stderr,
        )
        return 1
    finally:
        engine.dispose()


if __name__ == "__main__":
    raise SystemExit(main())
