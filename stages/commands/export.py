"""``normals export``, ``add-meshes`` and ``import-normals``: clouds out as PCPNet files, a user's meshes in as a
benchmark (``--test-only``: a test block, as FamousShape, predicted by another dataset's network), other tools'
predicted normals in as table rows.

export writes, per shape, ``X.xyz`` and ``X.normals`` (each float32 value's shortest round-trip text, so the files
read back as the stored cloud) and ``X.pidx`` (one index per line), the three whole or none, plus list files named as
PCPNet names them (``trainingset.txt``, ``testset_no_noise.txt``, ...).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import yaml

from pipeline.api import Workspace
from pipeline.cli import Command
from pipeline.errors import EXIT_CODES, SetupError, worst
from pipeline.files import read_regular, write_whole
from pipeline.manifest import datasets_file
from stages.datasets import PCPNET_TEST_LISTS
from stages.formats.cloud_io import mesh_suffixes, text_rows

LIST_NAMES = {"train": "trainingset.txt", **{f"test/{c}": name for c, name in PCPNET_TEST_LISTS.items()}}


def write_pcpnet_files(out: Path, name: str, points: np.ndarray, normals: np.ndarray, pidx: np.ndarray) -> None:
    """Write one cloud in PCPNet's text format, the three files whole or none: points (N,3) f32, normals (N,3) f32,
    pidx (P,) int."""
    write_whole({out / f"{name}.xyz": lambda fh: fh.write(text_rows(points)),
                 out / f"{name}.normals": lambda fh: fh.write(text_rows(normals)),
                 out / f"{name}.pidx": lambda fh: fh.write("".join(f"{i}\n" for i in pidx.tolist()).encode())})


def export(ws: Workspace, dataset: str, out: Path, shapes: list[str] | None = None, *, scheduler: str = "threads",
           workers: int | None = None) -> list[str]:
    """Compute (or reuse) the source stores of ``dataset`` on ``scheduler`` and write them to ``out`` as PCPNet
    files."""
    view = ws.view(dataset)
    wanted = shapes or list(view.members)
    unknown = [s for s in wanted if s not in view.members]
    if unknown:
        raise SetupError(f"dataset {dataset!r} has no shape {unknown[0]!r}")
    report = ws.run(datasets=[dataset], only=["source"], scheduler=scheduler, workers=workers, keep_going=True)
    failed = {str(r.unit): r.error for r in report.failures}
    if failed:
        raise SetupError(f"cannot export: {len(failed)} source units failed, e.g. {next(iter(failed.items()))}")
    out.mkdir(parents=True, exist_ok=True)
    for shape in wanted:
        store = ws.open("source", dataset, shape)
        write_pcpnet_files(out, shape, store["points"], store["normals"], store["pidx"])
    for group, members in view.groups.items():
        chosen = [m for m in members if m in wanted]
        if chosen and group in LIST_NAMES:
            text = "".join(f"{m}\n" for m in chosen).encode()
            write_whole({out / LIST_NAMES[group]: lambda fh, text=text: fh.write(text)})
    return wanted


def _export_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shape", action="append", help="only these shapes (repeatable)")
    parser.add_argument("--out", type=Path, required=True, help="folder to write the PCPNet files into")


def cmd_export(args: argparse.Namespace, ws: Workspace) -> int:
    written = export(ws, args.dataset, args.out, args.shape, scheduler=args.scheduler, workers=args.workers)
    print(f"wrote {len(written)} shapes of {args.dataset!r} to {args.out} (.xyz .normals .pidx and list files)")
    return 0


TO_HELP = ("datasets file to record it in (default: the project's datasets file, $NORMALS_DATASETS or "
           "./normals_datasets.yaml, which every command reads)")


def _manifest_flag(to: Path) -> str:
    """The ``--manifest`` a later command needs to see ``to``: none for the project's datasets file."""
    return "" if to.resolve() == datasets_file().resolve() else f" --manifest {to}"


def _read_manifest(path: Path) -> dict:
    """The datasets file's YAML as data ({} where it is absent); the file was validated by the manifest loader."""
    if not path.exists():
        return {}
    return yaml.safe_load(read_regular(path, SetupError, "a YAML datasets file").decode("utf-8")) or {}


def _put_back(to: Path, before: bytes | None) -> None:
    """The datasets file as it was before an entry was recorded (absent if it was)."""
    if before is None:
        to.unlink(missing_ok=True)
    else:
        write_whole({to: lambda fh: fh.write(before)})


def _record_and_run(ws: Workspace, args: argparse.Namespace, name: str, entry: dict, stage: str):
    """Write ``entry`` as dataset ``name`` into the manifest file ``args.to`` (kept with its other datasets), then
    compute ``stage`` for it with that file merged last. Returns (workspace, exit code).

    Where a unit fails, the file is put back as it was, so a later command never meets an entry whose data cannot be
    read, and each failure is one stderr line, once per problem: the generator's six clouds of one bad mesh fail
    alike and are one line."""
    to = args.to
    before = read_regular(to, SetupError, "a YAML datasets file") if to.exists() else None
    manifest = _read_manifest(to)
    manifest.setdefault("datasets", {})[name] = entry
    text = yaml.safe_dump(manifest, sort_keys=False).encode()
    write_whole({to: lambda fh: fh.write(text)})
    # last, so the entry just written is the one computed, even where a --manifest file names the same dataset
    others = [p for p in ws.manifest_paths if p.resolve() != to.resolve()]
    ws = Workspace(ws.pipeline, [*others, to], ws.cache.root)
    try:
        ws.view(name)
        report = ws.run(datasets=[name], only=[stage], scheduler=args.scheduler, workers=args.workers,
                        keep_going=True)
    except BaseException:
        _put_back(to, before)
        raise
    if report.ok:
        return ws, EXIT_CODES["ok"]
    _put_back(to, before)
    alike: dict[str, list[str]] = {}
    for r in report.failures:
        alike.setdefault(r.error, []).append(str(r.unit))
    for error, units in alike.items():
        more = f" (and {len(units) - 1} more units alike)" if len(units) > 1 else ""
        print(f"failed {units[0]}: {error}{more}", file=sys.stderr)
    return ws, EXIT_CODES[worst(r.kind or "internal" for r in report.failures)]


TEST_ONLY_MODEL = "synth"  # the dataset whose network predicts a test-only mesh block unless --model says


def _add_meshes_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("paths", nargs="+", type=Path, metavar="FOLDER_OR_FILE",
                        help=f"mesh files ({', '.join(s[1:].upper() for s in mesh_suffixes())}) and/or folders of "
                             "them (every mesh in each), read in place; each mesh is a shape named by its file name "
                             "without suffix")
    parser.add_argument("--name", required=True, help="name of the new dataset")
    parser.add_argument("--to", type=Path, default=None, help=TO_HELP)
    parser.add_argument("--points", type=int, default=100_000, help="points per generated cloud (default 100000)")
    parser.add_argument("--train", action="append", default=[], help="mesh names to use for training (repeatable)")
    parser.add_argument("--test-only", action="store_true",
                        help="no training shapes: every mesh goes to the six test columns, predicted by the network "
                             "trained on --model")
    parser.add_argument("--model", default=None, metavar="DATASET",
                        help=f"with --test-only: the dataset whose network predicts this one, trained under the same "
                             f"-p settings (default {TEST_ONLY_MODEL})")


def cmd_add_meshes(args: argparse.Namespace, ws: Workspace) -> int:
    missing = [p for p in args.paths if not p.exists()]
    if missing:
        raise SetupError(f"{missing[0]}: no such file or folder")
    if args.test_only and args.train:
        raise SetupError("add-meshes: --train and --test-only exclude each other (a test-only dataset has no "
                         "training shapes)")
    if args.model is not None and not args.test_only:
        raise SetupError("add-meshes: --model applies with --test-only (a dataset with training shapes is "
                         "predicted by its own network)")
    entry: dict = {"kind": "mesh_dir"}
    if len(args.paths) == 1 and args.paths[0].is_dir():
        entry["root"] = str(args.paths[0].resolve())
    else:
        entry["meshes"] = [str(p.resolve()) for p in args.paths]
    entry |= {"points": args.points, "train": args.train}
    model = args.model or TEST_ONLY_MODEL
    if args.test_only:
        if model == args.name:
            raise SetupError(f"add-meshes: a test-only dataset cannot be predicted by its own network (--model "
                             f"{model}); name a dataset with training shapes")
        ws.manifest.entry(model)  # an unknown name fails here, in one line, before anything is written
        entry["params"] = {"predict": {"model": model}}
    args.to = args.to or datasets_file()
    ws, code = _record_and_run(ws, args, args.name, entry, "source")
    if code != EXIT_CODES["ok"]:
        return code
    view = ws.view(args.name)
    role = f", test only: predicted by the network of {model!r}" if args.test_only else ""
    print(f"dataset {args.name!r} ({len(view.members)} clouds{role}) added to {args.to}; "
          f"use: normals run{_manifest_flag(args.to)} --dataset {args.name}")
    return code


def _import_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", type=Path, help="folder of <shape>.normals files (N rows, or P rows for the .pidx)")
    parser.add_argument("--method", required=True, help="the name its rows get in the tables")
    parser.add_argument("--to", type=Path, default=None, help=TO_HELP)


def _portable_entry(ws: Workspace, name: str) -> dict:
    """The dataset's manifest entry as plain data, with relative paths (root, a mesh_dir's meshes) made absolute so
    it can move files."""
    entry = ws.manifest.entry(name)
    data = entry.model.model_dump(mode="json")

    def portable(path: str) -> str:
        return path if "$" in path or Path(path).is_absolute() else str((entry.base_dir / path).resolve())

    if data.get("root"):
        data["root"] = portable(data["root"])
    if data.get("meshes"):
        data["meshes"] = [portable(path) for path in data["meshes"]]
    if entry.params:
        data["params"] = {stage: dict(values) for stage, values in entry.params.items()}
    return data


def cmd_import_normals(args: argparse.Namespace, ws: Workspace) -> int:
    view = ws.view(args.dataset)
    folder = args.dir.resolve()
    if not folder.is_dir():
        raise SetupError(f"{args.dir}: not a folder")
    tests = [s for s in view.members if view.in_group(s, "test")]
    found = [s for s in tests if (folder / f"{s}.normals").is_file()]
    if not found:
        raise SetupError(f"{folder}: no <shape>.normals file for any test shape of {args.dataset!r} "
                         f"(e.g. {tests[0]}.normals)")
    args.to = args.to or datasets_file()
    entry = _read_manifest(args.to).get("datasets", {}).get(args.dataset) or _portable_entry(ws, args.dataset)
    entry.setdefault("imported", {})[args.method] = str(folder)
    _, code = _record_and_run(ws, args, args.dataset, entry, "imported")
    if code != EXIT_CODES["ok"]:
        return code
    print(f"method {args.method!r}: normals of {len(found)} of {len(tests)} test shapes imported, recorded in "
          f"{args.to}; tables: normals report{_manifest_flag(args.to)} --dataset {args.dataset}")
    return code


COMMANDS = (
    Command("export", "write a dataset's clouds as PCPNet-format files", _export_args, cmd_export, datasets="one",
            compute=True),
    Command("add-meshes", "make a PCPNet-protocol benchmark from mesh files or folders (recorded in the project's "
            "datasets file)", _add_meshes_args, cmd_add_meshes, compute=True),
    Command("import-normals", "read another tool's predicted .normals so its rows join the tables", _import_args,
            cmd_import_normals, datasets="one", compute=True),
)
