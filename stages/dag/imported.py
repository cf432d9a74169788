"""Stage ``imported``: normals predicted by other tools, read from their ``.normals`` files (the PCPNet-family
output convention: one ``<shape>.normals`` per shape, N rows for every point or P rows for the .pidx points)
-> normal rows (stages/normal_rows.py): normals (M,P,3) f32 at the evaluation points, family ``imported`` named by
the method, in the order of the dataset's ``imported`` map.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.errors import InputError
from pipeline.files import read_regular
from pipeline.stage import Dep, NoParams, Result, Stage
from stages.formats.pcpnet_io import line_of_row, parse_float_table
from stages.normal_rows import KIND, OUTPUT, Row, declare_family, rows_result
from stages.selectors import has_imports, imported_methods

NAME = "imported"
# bumped whenever the same inputs would give other bytes, so no store of other code is reused (the git log of this
# file says what each bump changed)
VERSION = 2
OUTPUTS = (OUTPUT,)


def _files(view: DatasetView, shape: str | None, params: NoParams) -> dict[str, Path]:
    # every method's file has the same name, so the method labels them
    return {f"{method}/{shape}.normals": folder / f"{shape}.normals"
            for method, folder in imported_methods(view).items() if (folder / f"{shape}.normals").is_file()}


def compute(ctx: Context, params: NoParams) -> Result:
    source = ctx.load("source")
    pidx, n = source["pidx"], source.attrs["n_points"]
    rows = []
    for method, folder in imported_methods(ctx.dataset).items():
        path = folder / f"{ctx.member}.normals"
        if not path.exists():
            raise InputError(f"{path}: missing; method {method!r} has no normals for shape {ctx.member!r}")
        data = read_regular(path, InputError, "a .normals file")
        normals = parse_float_table(path, data)
        if len(normals) not in (n, len(pidx)):
            raise InputError(f"{path}: {len(normals)} rows; expected {n} (every point) or {len(pidx)} (the .pidx "
                             "points)")
        read = pidx if len(normals) == n else np.arange(len(pidx))  # the file's rows that become table rows
        zero = read[np.linalg.norm(normals[read], axis=1) == 0]
        if zero.size:
            raise InputError(f"{path}:{line_of_row(data, zero[0])}: zero-length normal ({zero.size} such rows read)")
        rows.append(normals[read].astype(np.float32))
    return rows_result([Row("imported", name=method) for method in imported_methods(ctx.dataset)], rows, len(pidx))



declare_family("imported")  # its rows carry no parameters: ``imported`` selects them all

STAGE = Stage(NAME, VERSION, compute, OUTPUTS, deps=(Dep("source"),), applies=has_imports, input_files=_files,
              provides=(KIND,), description="normals predicted by other tools, at the evaluation points")
