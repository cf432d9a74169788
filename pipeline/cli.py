"""The command line: ``plan``, ``run``, ``status``, ``verify``, ``gc``, ``inspect`` (plus a domain's own commands).

``main(argv) -> int``. Every failure that reaches the user is one stderr line ``normals: error: PROBLEM`` naming
the file (and line) or the unit, and a ``run`` prints one line ``failed UNIT: PROBLEM`` per failed unit. Tracebacks
are for internal errors only: appended to ``<cache>/logs/errors.log`` (where the cache folder exists and is
writable; the line says where) and printed under ``--debug`` (accepted by every subcommand) or ``NORMALS_DEBUG=1``.

Exit codes: one per failure class of ``pipeline.errors`` (``EXIT_CODES``, ``EXIT_MEANINGS``; the ``--help`` epilog
lists them). A run whose units failed for several reasons exits with the most serious (input < environment <
internal < interrupted); a closed stdout pipe still exits 0.

Every command, the engine's and a domain's, is a ``Command`` declaring which standard options it takes (``-p``,
``--dataset``, ``--scheduler``/``--workers``, ``--cache``, ``--manifest``); ``build_parser`` adds them with one
wording (``STANDARD_HELP``), so a flag means the same wherever it appears and no command takes one it ignores. The
manifests of a command are ``pipeline.manifest.manifests_in_effect``: the shipped one, the project's datasets file,
then each ``--manifest``.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pipeline.api import Workspace, default_cache_dir
from pipeline.errors import EXIT_CODES, EXIT_MEANINGS, SetupError, classify, describe, worst
from pipeline.graph import PlanItem
from pipeline.manifest import DATASETS_ENV, DATASETS_FILE, manifests_in_effect
from pipeline.remote import RemoteUnavailable
from pipeline.screens import print_plan, print_run, run_json
from pipeline.stage import Pipeline
from pipeline.transfer import transfer_command

EXIT_OK, EXIT_FAILED = EXIT_CODES["ok"], EXIT_CODES["input"]
ERROR_LOG = Path("logs") / "errors.log"


@dataclass(frozen=True)
class Command:
    """A subcommand: its name, one-line help, its own options (``add_args``), the function that runs it
    (``func(args, workspace)``; the workspace is None for a command that takes neither cache nor manifests) and the
    standard options it takes, which the parser adds with one wording everywhere (``STANDARD_HELP``):

    - params: ``-p STAGE.PARAM=VALUE`` (``args.params``, parse it with ``parse_overrides``);
    - datasets: ``--dataset``, repeatable everywhere, default the manifest's default. ``"many"``: ``args.dataset``
      is the list as given (None: the default). ``"one"``: the command works on one dataset, refuses several with a
      one-line error, and finds ``args.dataset`` resolved to that one name;
    - compute: ``--scheduler`` and ``--workers`` (``args.scheduler``, ``args.workers``), for a command that may
      compute units;
    - cache / manifests: ``--cache`` and ``--manifest``, for a command that reads the cache / the datasets;
    - remote: ``--no-remote`` (``args.no_remote``), for a command whose plans consult the configured remote (every
      command that may compute does).
    """

    name: str
    help: str
    add_args: Callable[[argparse.ArgumentParser], None] | None
    func: Callable[[argparse.Namespace, Workspace | None], int]
    params: bool = False
    datasets: Literal["one", "many"] | None = None
    compute: bool = False
    cache: bool = True
    manifests: bool = True
    remote: bool = False


STANDARD_HELP = {
    "--cache": "cache folder (default $NORMALS_CACHE or .normals-cache)",
    "--manifest": f"a datasets file merged after the shipped manifest and the project's datasets file "
                  f"(${DATASETS_ENV} or ./{DATASETS_FILE}); repeatable, a later file's dataset wins",
    "--dataset": "dataset to work on (repeatable; 'all' for every one; default: the manifests' default); a command "
                 "that works on one dataset refuses several",
    "-p": "set a stage parameter, e.g. -p train.profile=cpu; VALUE is read as YAML (0.01, true, [mst, neural_gf]); "
          "repeatable",
    "--scheduler": "where units compute: sync | threads | processes | a dask.distributed scheduler ADDRESS "
                   "(default threads)",
    "--workers": "local worker count (default: one per core)",
    "--no-remote": "compute missing stores here instead of pulling them from the configured remote "
                   "($NORMALS_REMOTE or a datasets file's 'remote')",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own usage errors are set-up errors too
        raise SetupError(message)


def parse_overrides(pairs: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``["stage.param=value", ...]`` -> {stage: {param: value}}; values are read as YAML scalars."""
    import yaml

    out: dict[str, dict[str, Any]] = {}
    for pair in pairs:
        name, eq, text = pair.partition("=")
        stage, dot, param = name.partition(".")
        if not eq or not dot or not stage or not param:
            raise SetupError(f"-p {pair}: expected STAGE.PARAM=VALUE")
        try:
            value = yaml.safe_load(text) if text else ""
        except yaml.YAMLError:
            value = text
        out.setdefault(stage, {})[param] = value
    return out


def _split(values: Sequence[str] | None) -> list[str]:
    return [v for value in values or [] for v in value.split(",") if v]


def _standard(parser: argparse.ArgumentParser, command: Command) -> None:
    """Add the standard options ``command`` declares, each with its one help text."""
    # SUPPRESS: a subcommand without --debug must not reset the top-level parser's value
    parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="print the traceback of internal errors (or set NORMALS_DEBUG=1)")
    if command.cache:
        parser.add_argument("--cache", type=Path, default=None, help=STANDARD_HELP["--cache"])
    if command.manifests:
        parser.add_argument("--manifest", type=Path, action="append", default=[], help=STANDARD_HELP["--manifest"])
    if command.datasets:
        parser.add_argument("--dataset", action="append", default=None, help=STANDARD_HELP["--dataset"])
    if command.params:
        parser.add_argument("-p", dest="params", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                            help=STANDARD_HELP["-p"])
    if command.compute:
        parser.add_argument("--scheduler", default="threads", help=STANDARD_HELP["--scheduler"])
        parser.add_argument("--workers", type=int, default=None, help=STANDARD_HELP["--workers"])
    if command.compute or command.remote:
        parser.add_argument("--no-remote", action="store_true", help=STANDARD_HELP["--no-remote"])


def _targets(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--only", action="append", help="target stage(s): these and what they need")
    parser.add_argument("--force", action="append", help="recompute these stages' units")


def one_dataset(ws: Workspace, given: Sequence[str] | None, command: str) -> str:
    """The single dataset a one-dataset command works on: the one given, or the manifests' default."""
    names = ws.dataset_names(given)
    if len(names) != 1:
        raise SetupError(f"{command} works on one dataset; got {len(names)} ({', '.join(names)}): give one --dataset")
    return names[0]


def _plan_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    return {"datasets": args.dataset, "only": _split(args.only), "force": _split(args.force),
            "params": parse_overrides(args.params)}


def cmd_plan(args: argparse.Namespace, ws: Workspace) -> int:
    plan = ws.plan(**_plan_kwargs(args))
    if args.json:
        print(json.dumps([item.to_json() for item in plan], indent=1))
    else:
        print("manifests: " + ", ".join(map(str, ws.manifest_paths)))  # which files decided the datasets
        print_plan(plan)
    return EXIT_OK


def plan_or_local(ws: Workspace, keep_going: bool, **kwargs) -> list[PlanItem]:
    """``ws.plan(**kwargs)``; where the remote cannot be reached, with ``keep_going`` one stderr line and a plan that
    computes here instead (without it, the RemoteUnavailable: exit class 3)."""
    try:
        return ws.plan(**kwargs)
    except RemoteUnavailable as exc:
        if not keep_going:
            raise
        print(f"normals: warning: {exc}; computing here instead (--keep-going)", file=sys.stderr)
        ws.use_remote(False)
        return ws.plan(**kwargs)


def cmd_run(args: argparse.Namespace, ws: Workspace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    plan = plan_or_local(ws, args.keep_going, **_plan_kwargs(args))
    err = Console(stderr=True)
    to_run: dict[str, int] = {}
    for item in plan:
        if item.action in ("run", "pull"):
            to_run[item.unit.stage] = to_run.get(item.unit.stage, 0) + 1
    progress = Progress(TextColumn("{task.description:<16}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                        console=err, disable=args.no_progress or args.quiet or args.json or not err.is_terminal
                        or not to_run)
    tasks = {stage: progress.add_task(stage, total=n) for stage, n in to_run.items()}
    started = time.monotonic()
    with progress:
        report = ws.run(scheduler=args.scheduler, workers=args.workers, keep_going=args.keep_going, plan=plan,
                        on_done=lambda r: progress.advance(tasks[r.unit.stage]) if r.unit.stage in tasks else None)
    seconds = time.monotonic() - started
    failures = report.failures
    summary = None
    if not failures and ws.pipeline.summarise is not None:
        summary = ws.pipeline.summarise(ws, plan, parse_overrides(args.params))
    if args.json:
        print(json.dumps(run_json(report, seconds, summary), indent=1))
    elif not args.quiet:
        print_run(report, seconds, summary, units=args.units)
    for r in report.recovered:
        # a damaged input the run found, set aside and recomputed: the run's result stands, but the user hears of it
        print(f"recomputed after damage (found by {r.unit}): {r.error}", file=sys.stderr)
    log = _log_tracebacks(ws.cache.root, [(f"{r.unit} (key {r.key})", r.traceback) for r in failures if r.traceback])
    for r in failures:
        # plain prints: each failure stays one unwrapped line that a user can grep
        print(f"failed {r.unit}: {r.error}" + (_traceback_note(log) if r.traceback else ""), file=sys.stderr)
        if r.traceback and _debug(args):
            print(r.traceback, file=sys.stderr, end="")
    return EXIT_CODES[worst(r.kind or "internal" for r in failures)]


def cmd_status(args: argparse.Namespace, ws: Workspace) -> int:
    status = ws.status(args.dataset, params=parse_overrides(args.params))
    rows = {stage: {k: c.get(k, 0) for k in ("complete", "missing", "stale")} for stage, c in status.items()}
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        from rich.console import Console
        from rich.table import Table

        table = Table("stage", "complete", "missing", "stale", box=None)
        for stage, row in rows.items():
            table.add_row(stage, *(str(row[k]) for k in ("complete", "missing", "stale")))
        Console().print(table)
    return EXIT_OK


def cmd_verify(args: argparse.Namespace, ws: Workspace) -> int:
    report = ws.verify()
    for c in report.corrupt:
        fate = (f"set aside as {c.path.name}; the next run recomputes it" if c.set_aside
                else "left in place: the cache cannot be written")
        print(f"corrupt {c.stage} store: {c.error} ({fate})")
    for path in report.busy:
        print(f"busy {path.parent.name} store {path.name}: a writer holds its lock; verify again once it is done")
    ok = report.checked - len(report.corrupt)
    print(f"verified {report.checked} stores: {ok} ok, {len(report.corrupt)} corrupt, {len(report.busy)} busy")
    return EXIT_FAILED if report.corrupt else EXIT_OK


def cmd_gc(args: argparse.Namespace, ws: Workspace) -> int:
    keep = None
    if args.results or args.keep:
        keep = [*(ws.pipeline.results if args.results else ()), *_split(args.keep)]
    removed = ws.gc(params=parse_overrides(args.params), dry_run=args.dry_run, keep_stages=keep)
    for path in removed:
        print(("would remove " if args.dry_run else "removed ") + str(path.relative_to(ws.cache.root)))
    print(f"{len(removed)} stores {'to remove' if args.dry_run else 'removed'}")
    return EXIT_OK


def cmd_inspect(args: argparse.Namespace, ws: Workspace) -> int:
    if args.stage not in ws.pipeline.stage_names:
        raise SetupError(f"unknown stage {args.stage!r} (stages: {', '.join(ws.pipeline.stage_names)})")
    inspector = ws.pipeline.stage(args.stage).inspector
    reporting = inspector is not None and not args.store
    if reporting and args.json:
        raise SetupError(f"inspect {args.stage}: --json applies to the store listing only (add --store)")
    ignored = [] if reporting else [flag for flag, given in (
        ("--out", args.out is not None), ("--scheduler", args.scheduler != "threads"),
        ("--workers", args.workers is not None)) if given]
    if ignored:
        reports = ", ".join(s.name for s in ws.pipeline.stages if s.inspector is not None)
        raise SetupError(f"inspect {args.stage}: {ignored[0]} applies to a stage's own report ({reports}), not to a "
                         "store listing")
    if reporting:
        print(inspector(ws, dataset=args.dataset, member=args.member, params=parse_overrides(args.params), out=args.out,
                        scheduler=args.scheduler, workers=args.workers))
        return EXIT_OK
    store = ws.open(args.stage, args.dataset, args.member, params=parse_overrides(args.params))
    info = {"stage": args.stage, "key": store.key, "path": str(store.path),
            "arrays": {name: {"shape": rec["shape"], "dtype": rec["dtype"],
                              "chunks": list(store.zarr_array(name).chunks), "sha256": rec["sha256"]}
                       for name, rec in store.arrays.items()},
            "attrs": store.attrs}
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        print(f"{args.stage} store {store.key}\n  path {store.path}")
        for name, a in info["arrays"].items():
            print(f"  {name:<12} {str(tuple(a['shape'])):<16} {a['dtype']:<6} chunks {tuple(a['chunks'])}")
        for k, v in store.attrs.items():
            print(f"  @{k} = {v}")
    return EXIT_OK


def cmd_push(args: argparse.Namespace, ws: Workspace) -> int:
    return transfer_command(ws, "push", args.remote, args.dataset, _split(args.only), parse_overrides(args.params),
                            _split(args.stage) or None, args.quiet)


def cmd_pull(args: argparse.Namespace, ws: Workspace) -> int:
    return transfer_command(ws, "pull", args.remote, args.dataset, _split(args.only), parse_overrides(args.params),
                            _split(args.stage) or None, args.quiet)


def _transfer_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("remote", nargs="?", default=None,
                        help="a folder or URL (file://, http(s):// to pull, s3:// and others with their fsspec "
                             "package); default: the configured remote")
    parser.add_argument("--only", action="append", help="target stage(s): these and what they need")
    parser.add_argument("--stage", action="append", help="copy the stores of these stages only (repeatable)")
    parser.add_argument("--quiet", action="store_true", help="print nothing but refusals")


def _plan_args(parser: argparse.ArgumentParser) -> None:
    _targets(parser)
    parser.add_argument("--json", action="store_true", help="a JSON list of {stage, unit, action, reason, ...}")


def _run_args(parser: argparse.ArgumentParser) -> None:
    _targets(parser)
    parser.add_argument("--keep-going", action="store_true", help="after a failure, finish every unit that can be")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    shown = parser.add_mutually_exclusive_group()
    shown.add_argument("--units", action="store_true", help="also list every computed unit and each stage's counts")
    shown.add_argument("--quiet", action="store_true", help="print nothing but failures (the exit code tells)")
    shown.add_argument("--json", action="store_true",
                       help="one JSON object: counts, failures, the result and the files written")


def _status_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="a JSON object stage -> {complete, missing, stale}")


def _gc_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dry-run", action="store_true", help="list what would be removed, remove nothing")
    parser.add_argument("--keep", action="append", metavar="STAGE",
                        help="keep the stores of these stages only (repeatable); the others are recomputed only where "
                             "a unit that runs needs them")
    parser.add_argument("--results", action="store_true",
                        help="keep the result stores only (trained models and tables), dropping intermediate ones")


def _inspect_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("stage")
    parser.add_argument("--member", "--shape", dest="member", help="the dataset member (a shape) of a per-member stage")
    parser.add_argument("--json", action="store_true", help="the store listing as JSON")
    parser.add_argument("--store", action="store_true", help="list the store even where the stage has its own report")
    parser.add_argument("--out", type=Path, default=None, help="folder for a stage report's tables and figures")


ENGINE_COMMANDS = (
    Command("plan", "show each unit's action (run/pull/reuse/skip) and why", _plan_args, cmd_plan, params=True,
            datasets="many", remote=True),
    Command("run", "compute what the plan says to run", _run_args, cmd_run, params=True, datasets="many",
            compute=True),
    Command("status", "per stage: complete / missing / stale units", _status_args, cmd_status, params=True,
            datasets="many"),
    # verify reads every store of the cache, whatever the manifests say
    Command("verify", "re-read every store against its checksums; set corrupt ones aside", None, cmd_verify,
            manifests=False),
    Command("push", "copy the selection's complete stores to a remote", _transfer_args, cmd_push, params=True,
            datasets="many"),
    Command("pull", "fetch the selection's stores a remote holds, each checked before it is published",
            _transfer_args, cmd_pull, params=True, datasets="many"),
    # gc keeps what the plans of every dataset reference, so it takes no --dataset
    Command("gc", "remove stores no current plan references", _gc_args, cmd_gc, params=True),
    # a stage's own report (inspect confidence, inspect train) computes what it shows
    Command("inspect", "a store's key, arrays, shapes, dtypes and attributes (or a stage's own report)",
            _inspect_args, cmd_inspect, params=True, datasets="one", compute=True),
)


def build_parser(prog: str, extra: Sequence[Command] = ()) -> argparse.ArgumentParser:
    """The parser of the engine's commands and ``extra``: each command's own options, then its standard ones."""
    epilog = "exit codes:\n" + "".join(f"  {code:<4} {kind:<12} {EXIT_MEANINGS[kind]}\n"
                                        for kind, code in EXIT_CODES.items())
    parser = _Parser(prog=prog, description="Cached, staged pipeline for point-cloud normal estimation.",
                     epilog=epilog + "A run whose units failed for several reasons exits with the most serious.",
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help="print the traceback of internal errors "
                        "(or set NORMALS_DEBUG=1); accepted after any subcommand too")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for command in (*ENGINE_COMMANDS, *extra):
        p = sub.add_parser(command.name, help=command.help, description=command.help)
        if command.add_args is not None:
            command.add_args(p)
        _standard(p, command)
        p.set_defaults(declared=command)
    return parser


def _debug(args: argparse.Namespace | None) -> bool:
    return bool(getattr(args, "debug", False)) or os.environ.get("NORMALS_DEBUG", "") not in ("", "0")


def _log_tracebacks(cache_root: Path, entries: list[tuple[str, str]]) -> Path | None:
    """Append (title, traceback) entries to the cache's error log; its path, or None when there is nothing to log,
    no cache folder (``estimate`` must not create one) or the folder refuses the write (a full or read-only disk)."""
    if not entries or not cache_root.is_dir():
        return None
    path = cache_root / ERROR_LOG
    stamp = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a", encoding="utf-8") as fh:
            fh.writelines(f"== {stamp} {title}\n{tb}\n" for title, tb in entries)
    except OSError:
        return None
    return path


def _traceback_note(log: Path | None) -> str:
    return f" (traceback in {log}; --debug prints it)" if log is not None else " (--debug prints the traceback)"


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's last flush into a closed pipe cannot fail again."""
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):  # a stdout without a file descriptor (captured by a test) has nothing to flush
        pass


def main(argv: Sequence[str] | None = None, *, pipeline: Pipeline, shipped_manifest: Path, prog: str = "normals",
         extra: Sequence[Command] = ()) -> int:
    """The error boundary: whatever a command raises becomes one stderr line and the exit code of its class."""
    if argv is None:  # started as a command: SIGTERM and a second Ctrl-C end it (in-process callers keep their own)
        from pipeline.interrupts import install

        install()
    argv = list(sys.argv[1:] if argv is None else argv)
    args: argparse.Namespace | None = None
    try:
        args = build_parser(prog, extra).parse_args(argv)
        command: Command = args.declared
        ws = None
        if command.cache or command.manifests:
            manifests = (manifests_in_effect(shipped_manifest, args.manifest) if command.manifests
                         else [shipped_manifest])
            cache = Path(getattr(args, "cache", None) or default_cache_dir())
            if cache.exists() and not cache.is_dir():  # else mkdir fails deep inside, as an internal error
                raise SetupError(f"{cache}: is a file, not a cache folder (--cache or $NORMALS_CACHE)")
            ws = Workspace(pipeline, manifests, cache, remote=False if getattr(args, "no_remote", False) else None)
        if command.datasets == "one":
            args.dataset = one_dataset(ws, args.dataset, command.name)
        return command.func(args, ws)
    except BrokenPipeError:  # output piped into `head` and closed early
        _quiet_stdout()
        return EXIT_OK
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_CODES["interrupted"]
    except Exception as exc:  # the boundary: every other failure, whatever its class, ends as one line
        kind, line = classify(exc), describe(exc)
        if kind == "internal":
            tb = traceback.format_exc()
            cache = getattr(args, "cache", None) or default_cache_dir()
            line += _traceback_note(_log_tracebacks(Path(cache), [(f"{prog} {' '.join(argv)}", tb)]))
        print(f"{prog}: error: {line}", file=sys.stderr)
        if kind == "internal" and _debug(args):
            print(tb, file=sys.stderr, end="")
        return EXIT_CODES[kind]
