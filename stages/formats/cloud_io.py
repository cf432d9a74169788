"""Users' point clouds and meshes by file suffix: one registry (``FORMATS``) from a suffix to its reader, its check
and its writer, read by ``normals estimate`` / ``denoise``, a ``mesh_dir`` dataset and the generator's meshes.

A format is one ``CloudFormat`` and one ``register`` call. The shipped ones: ``.xyz`` (3 columns; PCPNet's format),
``.ply`` (ASCII or binary, read by ``stages.formats.cloud_formats``: the header is checked against the body), ``.pcd``
(PCL, ASCII or binary, fields x y z as float32/float64) and ``.normals`` (normals only, written beside an ``.xyz``);
``.obj``, ``.off`` and ``.stl`` are meshes that trimesh reads, OFF and binary STL after their counts are checked.
A suffix with no reader of its own is read by trimesh (OBJ, OFF, STL, GLB...: the vertices).

read_cloud(path) -> points (N,3) float64; write_normals(path, points, normals) writes by the suffix: ``.ply`` (binary
PLY: x y z float32, or float64 where float32 would move a point, and nx ny nz float32), ``.xyz`` (and a ``.normals``
beside it) or ``.normals``. Text holds each value's shortest round-trip form (``repr``: float64 points, float32
normals), so a micrometre-scale cloud or one offset by 1e6 reads back exactly. The files are written whole or not at
all, a pair together (``pipeline.files.write_whole``), and never over the cloud read (``protect``).
"""
from __future__ import annotations

import io
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.files import not_regular, read_regular, write_whole
from stages.formats.cloud_formats import check_off, check_stl, read_pcd, read_ply
from stages.formats.pcpnet_io import FLOAT32_MAX, parse_float_table


@dataclass(frozen=True)
class CloudFormat:
    """What the project does with the files of one suffix.

    suffix: the file suffix, lower case with its dot (``.ply``).
    read: (path, data: the file's bytes) -> points (N, 3) float64, N the file's points in its order (range-checked
        by ``read_cloud``); None: trimesh reads the file's vertices.
    check: (path, data) -> None, raising InputError naming the file when its header's counts disagree with its body;
        run before trimesh reads a mesh of this suffix (trimesh reads a short or long body without a word).
    mesh: a mesh format: a ``mesh_dir`` dataset's shapes are its files of these suffixes (read by trimesh).
    write: (points (N, 3) float64, normals (N, 3) float32, row i one point) -> the file's bytes; None: not an
        output format.
    beside: suffixes of registered formats with a writer, written beside this one from the same points and normals
        (an ``.xyz``'s ``.normals``), whole together with it.
    points: whether the written files hold the points (``.normals`` holds normals only, so it is no denoised cloud).
    note: what help texts say after the suffix of an output format (``(points + normals)``).
    """

    suffix: str
    read: Callable[[Path, bytes], np.ndarray] | None = None
    check: Callable[[Path, bytes], object] | None = None
    mesh: bool = False
    write: Callable[[np.ndarray, np.ndarray], bytes] | None = None
    beside: tuple[str, ...] = ()
    points: bool = True
    note: str = ""


FORMATS: dict[str, CloudFormat] = {}
# listed first among the output formats: the one estimate and denoise write by default
DEFAULT_OUTPUT = ".ply"


def register(fmt: CloudFormat) -> CloudFormat:
    """Add ``fmt`` to FORMATS; help and error texts list the formats in registration order. ValueError for a suffix
    that is not lower case with one leading dot or that is registered already."""
    if not (fmt.suffix.startswith(".") and fmt.suffix == fmt.suffix.lower() and "." not in fmt.suffix[1:]):
        raise ValueError(f"format suffix {fmt.suffix!r}: expected one lower-case suffix with its dot, e.g. '.ply'")
    if fmt.suffix in FORMATS:
        raise ValueError(f"format {fmt.suffix!r} is registered already")
    FORMATS[fmt.suffix] = fmt
    return fmt


def output_suffixes(points: bool = False) -> list[str]:
    """The suffixes write_normals takes, the default first; ``points``: only those whose files hold the points."""
    found = [s for s, f in FORMATS.items() if f.write is not None and (f.points or not points)]
    return sorted(found, key=lambda s: s != DEFAULT_OUTPUT)


def input_suffixes() -> list[str]:
    """The suffixes read_cloud reads with a reader of their own (any other goes to trimesh)."""
    return [s for s, f in FORMATS.items() if f.read is not None]


def mesh_suffixes() -> list[str]:
    """The suffixes of mesh files (a ``mesh_dir`` dataset's shapes)."""
    return [s for s, f in FORMATS.items() if f.mesh]


def _listed(suffixes: list[str]) -> str:
    """``.ply, .xyz or .normals``."""
    return f"{', '.join(suffixes[:-1])} or {suffixes[-1]}" if len(suffixes) > 1 else "".join(suffixes)


def output_help(points: bool = False) -> str:
    """The output formats for a command's help: ``.ply (points + normals), .xyz (+ .normals) or .normals``."""
    return _listed([f"{s} {FORMATS[s].note}".rstrip() for s in output_suffixes(points)])


def input_help() -> str:
    """What read_cloud reads, for a command's help: ``.xyz, .ply, .pcd or any file trimesh reads``."""
    return f"{', '.join(input_suffixes())} or any file trimesh reads"


class _OutputSuffixes(Sequence[str]):
    """``output_suffixes()`` as a sequence read when used, so a format registered after import is in it."""

    def __getitem__(self, index):
        return output_suffixes()[index]

    def __len__(self) -> int:
        return len(output_suffixes())

    def __iter__(self) -> Iterator[str]:
        return iter(output_suffixes())

    def __contains__(self, suffix: object) -> bool:
        return suffix in output_suffixes()

    def __repr__(self) -> str:
        return repr(tuple(output_suffixes()))


OUTPUT_SUFFIXES: Sequence[str] = _OutputSuffixes()


def _read_trimesh(path: Path, check: Callable[[Path, bytes], object] | None) -> np.ndarray:
    import trimesh

    data = read_regular(path, InputError, "a point cloud or mesh file")
    if not data.strip():
        raise InputError(f"{path}: empty file")
    if check is not None:
        check(path, data)

    # trimesh raises whatever its parsers raise for a damaged or unknown file: all mean "unreadable"
    try:
        loaded = trimesh.load(path, process=False)
        if isinstance(loaded, trimesh.Scene):
            loaded = loaded.to_geometry() if hasattr(loaded, "to_geometry") else loaded.dump(concatenate=True)
        return np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    except Exception as exc:  # noqa: BLE001
        raise InputError(f"{path}: cannot be read as a point cloud or mesh ({type(exc).__name__}: {exc})") from None


def read_cloud(path: Path) -> np.ndarray:
    """points (N,3) float64, finite and within float32 range, N >= 1; InputError naming the file for anything
    unreadable or whose header and body disagree."""
    path = Path(path)
    problem = not_regular(path, "a point cloud file")
    if problem is not None:
        raise InputError(problem)
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is None or fmt.read is None:
        points = _read_trimesh(path, fmt.check if fmt is not None else None)
    else:
        data = read_regular(path, InputError, "a point cloud file")
        if not data.strip():
            raise InputError(f"{path}: empty file")
        points = fmt.read(path, data)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InputError(f"{path}: no points")
    bad = ~(np.abs(points) <= FLOAT32_MAX).all(axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        what = "not finite" if not np.isfinite(points[row]).all() else "beyond float32 range"
        raise InputError(f"{path}: point {row} is {what}: {points[row].tolist()}")
    return points


def check_declared_counts(path: Path) -> None:
    """Refuse a mesh whose header's counts disagree with its body (a format's ``check``: PLY, OFF, binary STL),
    before trimesh reads it without a word (the generator's meshes); files of other suffixes are left to their
    reader."""
    path = Path(path)
    problem = not_regular(path, "a mesh file")
    if problem is not None:
        raise InputError(problem)
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is not None and fmt.check is not None:
        data = read_regular(path, InputError, "a mesh file")
        if not data.strip():
            raise InputError(f"{path}: empty file")
        fmt.check(path, data)


def output_files(path: Path) -> list[Path]:
    """The files ``write_normals(path, ...)`` writes: ``path``, then those of its format's ``beside`` (for ``.xyz``
    the ``.normals`` beside it)."""
    path = Path(path)
    fmt = FORMATS.get(path.suffix.lower())
    return [path, *(path.with_suffix(s) for s in (fmt.beside if fmt is not None else ()))]


def text_rows(values: np.ndarray) -> bytes:
    """values (N, C) float32 or float64 as N lines of C space-separated values, each the shortest text that reads
    back as the same float of its dtype (pandas writes ``repr``; 2x numpy's ``%.6f`` time, which loses digits)."""
    import pandas as pd

    out = io.StringIO()
    pd.DataFrame(values).to_csv(out, sep=" ", header=False, index=False, lineterminator="\n")
    return out.getvalue().encode("ascii")


def _ply(points: np.ndarray, normals: np.ndarray) -> bytes:
    # float32 coordinates when they hold every point exactly (a float32 input), else float64: a cloud offset by 1e6
    # moves by up to 0.03 in float32
    exact = bool((points.astype(np.float32).astype(np.float64) == points).all())
    kind, name = ("<f4", "float") if exact else ("<f8", "double")
    fields = [(a, kind) for a in "xyz"] + [("n" + a, "<f4") for a in "xyz"]
    body = np.empty(len(points), dtype=fields)
    for i, a in enumerate("xyz"):
        body[a], body["n" + a] = points[:, i], normals[:, i]
    header = ("ply\nformat binary_little_endian 1.0\n" f"element vertex {len(points)}\n"
              + "".join(f"property {name} {a}\n" for a in "xyz")
              + "".join(f"property float n{a}\n" for a in "xyz") + "end_header\n")
    return header.encode("ascii") + body.tobytes()


def _points_text(points: np.ndarray, normals: np.ndarray) -> bytes:
    return text_rows(points)


def _normals_text(points: np.ndarray, normals: np.ndarray) -> bytes:
    return text_rows(normals)


def write_normals(path: Path, points: np.ndarray, normals: np.ndarray, protect: tuple[Path, ...] = ()) -> list[Path]:
    """Write points (N,3) float64 and normals (N,3) float32 by ``path``'s suffix, whole or not at all; returns the
    files written. SetupError, before anything is written, if one of them is a ``protect`` file (the input)."""
    path = Path(path)
    suffix = path.suffix.lower()
    fmt = FORMATS.get(suffix)
    if fmt is None or fmt.write is None:
        raise InputError(f"{path}: unknown output format {suffix!r} (use {_listed(output_suffixes())})")
    formats = [fmt, *(FORMATS[s] for s in fmt.beside)]
    # each file's bytes are made as it is written, so a refused target costs nothing
    writers = {target: (lambda fh, write=f.write: fh.write(write(points, normals)))
               for target, f in zip(output_files(path), formats)}
    return write_whole(writers, protect=protect)


# The shipped formats. The order is the order help and errors list them in (the default output first): readers
# .xyz, .ply, .pcd; meshes .obj, .off, .ply, .stl; outputs .ply, .xyz, .normals.
register(CloudFormat(".obj", mesh=True))
register(CloudFormat(".off", check=check_off, mesh=True))
register(CloudFormat(".xyz", read=parse_float_table, write=_points_text, beside=(".normals",), note="(+ .normals)"))
register(CloudFormat(".normals", write=_normals_text, points=False))
register(CloudFormat(".ply", read=read_ply, check=read_ply, mesh=True, write=_ply, note="(points + normals)"))
register(CloudFormat(".pcd", read=read_pcd))
register(CloudFormat(".stl", check=check_stl, mesh=True))
