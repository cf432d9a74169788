"""Parses and validates data manifests: which datasets exist, of which source kind, with what settings.

A manifest is YAML: ``{default: NAME, datasets: {NAME: {kind: KIND, params: {STAGE: {PARAM: VALUE}}, ...}}}``, and
optionally ``remote: FOLDER_OR_URL``, the remote of stores that plans consult (pipeline.remote).
Each dataset entry is validated by the pydantic model its pipeline registers for ``kind``; its optional ``params``
are that dataset's stage-parameter defaults (command-line ``-p`` still wins). Several files merge in order: a later
file's dataset entry replaces an earlier one of the same name, and its ``default`` wins. Every error is one line
``file:line: problem``.

The files in effect for a command (``manifests_in_effect``): the application's shipped manifest, then the project's
datasets file when it exists, then each ``--manifest`` file. The datasets file is ``./normals_datasets.yaml`` (or
``$NORMALS_DATASETS``): it lives with the user's project, beside the data and scripts it describes, where it can be
read, edited and committed; not in the cache, which gc, a copied or a shared cache (``$NORMALS_CACHE``) must be
free to drop without losing which datasets exist. Commands that record datasets (``add-meshes``,
``import-normals``) write there by default, so the next command finds them without flags.
"""
from __future__ import annotations

import codecs
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from pipeline.errors import SetupError
from pipeline.files import read_regular
from pipeline.validation import describe

DATASETS_FILE = "normals_datasets.yaml"
DATASETS_ENV = "NORMALS_DATASETS"
# A datasets file names folders and settings: kilobytes. The bound keeps a mistaken path (a cloud, a device) from
# being read whole.
MANIFEST_LIMIT = 16 << 20


def datasets_file() -> Path:
    """The project's datasets file: ``$NORMALS_DATASETS``, or ``normals_datasets.yaml`` in the current folder."""
    return Path(os.environ.get(DATASETS_ENV) or DATASETS_FILE)


def manifests_in_effect(shipped: Path, extra: Sequence[Path] = ()) -> list[Path]:
    """The manifest files a command merges, in order: ``shipped``, the project's datasets file if it exists (a
    missing one is no error: most projects have none until ``add-meshes`` writes it), then ``extra``."""
    local = datasets_file()
    return [shipped, *([local] if local.is_file() else []), *map(Path, extra)]


@dataclass(frozen=True)
class ManifestEntry:
    """One validated dataset entry and where it was written (for relative paths and error messages)."""

    name: str
    model: BaseModel
    file: Path
    line: int
    params: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    @property
    def where(self) -> str:
        return f"{self.file.name}:{self.line}"

    @property
    def base_dir(self) -> Path:
        return self.file.parent


@dataclass(frozen=True)
class Manifest:
    """The merged datasets files. remote: (the URL or folder of the remote of stores a plan consults, the folder a
    relative one is relative to), from the last file that names one."""

    default: str | None
    datasets: Mapping[str, ManifestEntry]
    remote: tuple[str, Path] | None = None

    def entry(self, name: str) -> ManifestEntry:
        if name not in self.datasets:
            import difflib

            close = difflib.get_close_matches(name, list(self.datasets), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(sorted(self.datasets))})"
            raise SetupError(f"unknown dataset {name!r}{hint}")
        return self.datasets[name]


def _line(node: yaml.Node, loc: Sequence[Any]) -> int:
    """1-based line of the YAML entry at ``loc`` (a pydantic error location): the line of its key in a mapping,
    or of its deepest existing parent."""
    mark = node.start_mark
    for part in loc:
        if isinstance(node, yaml.MappingNode):
            pair = next(((k, v) for k, v in node.value if k.value == str(part)), None)
            if pair is None:
                break
            mark, node = pair[0].start_mark, pair[1]
        elif isinstance(node, yaml.SequenceNode) and isinstance(part, int) and part < len(node.value):
            node = node.value[part]
            mark = node.start_mark
        else:
            break
    return mark.line + 1


def _read(path: Path) -> tuple[Any, yaml.Node | None]:
    data = read_regular(path, SetupError, "a YAML datasets file", limit=MANIFEST_LIMIT)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        marks = {codecs.BOM_UTF16_LE: "UTF-16", codecs.BOM_UTF16_BE: "UTF-16"}
        encoding = next((name for mark, name in marks.items() if data.startswith(mark)), None)
        line = data.count(b"\n", 0, exc.start) + 1
        raise SetupError(f"{path}: {encoding} text (expected UTF-8)" if encoding else
                         f"{path}:{line}: byte 0x{data[exc.start]:02x} is not UTF-8 text") from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f":{mark.line + 1}" if mark is not None else ""
        raise SetupError(f"{path.name}{line}: invalid YAML ({getattr(exc, 'problem', None) or exc})") from None
    return data, node


def load_manifest(paths: Sequence[Path], kinds: Mapping[str, type[BaseModel]]) -> Manifest:
    """Read, validate and merge manifest files in order."""
    default: str | None = None
    remote: tuple[str, Path] | None = None
    datasets: dict[str, ManifestEntry] = {}
    for path in paths:
        path = Path(path).resolve()
        data, root = _read(path)
        if data is None:
            continue
        if not isinstance(data, dict):
            raise SetupError(f"{path.name}:1: a manifest must be a mapping with 'datasets' (and optionally 'default')")
        unknown = sorted(set(data) - {"default", "datasets", "remote"})
        if unknown:
            raise SetupError(f"{path.name}:{_line(root, [unknown[0]])}: unknown top-level key {unknown[0]!r}"
                             " (allowed: default, datasets, remote)")
        if "remote" in data:
            if not isinstance(data["remote"], str) or not data["remote"]:
                raise SetupError(f"{path.name}:{_line(root, ['remote'])}: 'remote' must be a folder or URL")
            remote = (data["remote"], path.parent)
        if "default" in data:
            if not isinstance(data["default"], str):
                raise SetupError(f"{path.name}:{_line(root, ['default'])}: 'default' must be a dataset name")
            default = data["default"]
        entries = data.get("datasets") or {}
        if not isinstance(entries, dict):
            raise SetupError(f"{path.name}:{_line(root, ['datasets'])}: 'datasets' must be a mapping of name -> entry")
        for name, raw in entries.items():
            loc = ["datasets", name]
            line = _line(root, loc)
            if not isinstance(raw, dict) or "kind" not in raw:
                raise SetupError(f"{path.name}:{line}: dataset {name!r} needs a 'kind' ({', '.join(sorted(kinds))})")
            kind = raw["kind"]
            if kind not in kinds:
                raise SetupError(f"{path.name}:{_line(root, loc + ['kind'])}: dataset {name!r} has unknown kind "
                                 f"{kind!r} (known: {', '.join(sorted(kinds))})")
            params = raw.get("params") or {}
            if not isinstance(params, dict) or not all(isinstance(v, dict) for v in params.values()):
                raise SetupError(f"{path.name}:{_line(root, loc + ['params'])}: dataset {name!r}: params must map "
                                 "stage -> {param: value}")
            raw = {k: v for k, v in raw.items() if k != "params"}
            try:
                model = kinds[kind].model_validate(raw)
            except ValidationError as exc:
                err = exc.errors()[0]
                raise SetupError(f"{path.name}:{_line(root, loc + list(err['loc']))}: dataset {name!r}: "
                                 f"{describe(exc)}") from None
            datasets[name] = ManifestEntry(name, model, path, line, params)
    if default is not None and default not in datasets:
        raise SetupError(f"manifest default {default!r} is not a dataset (known: {', '.join(sorted(datasets))})")
    return Manifest(default, datasets, remote)
