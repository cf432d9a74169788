"""Strict readers for PCPNet-format text files: ``.xyz`` / ``.normals`` (N rows of 3 floats) and ``.pidx``.

The fast path parses with pandas' C reader (measured fastest of numpy.loadtxt, pandas and np.fromstring on a 100k
file: see ``benchmarks/ingest.py``); only when it reports a problem does a line-by-line scan find the first bad line,
so every error is one line ``file:line: problem`` and good files pay nothing for the precision.
"""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from pipeline.errors import InputError


def _first_bad_line(path: Path, data: bytes, columns: int) -> str:
    """Describe the first line that is not ``columns`` finite floats (slow, only called on failure)."""
    for number, raw in enumerate(data.splitlines(), start=1):
        tokens = raw.split()
        if not tokens:
            continue
        if len(tokens) != columns:
            return f"{path}:{number}: expected {columns} columns, found {len(tokens)}"
        for column, token in enumerate(tokens, start=1):
            try:
                value = float(token)
            except ValueError:
                text = token.decode("utf-8", errors="replace")
                return f"{path}:{number}: column {column} is not a number: {text!r}"
            if not math.isfinite(value):
                return f"{path}:{number}: column {column} is not finite: {token.decode()!r}"
    return f"{path}: unreadable as {columns}-column text"


def parse_float_table(path: Path, data: bytes, columns: int = 3) -> np.ndarray:
    """Parse whitespace-separated rows of ``columns`` finite floats.

    Returns (N, columns) float64, the same values as ``float()`` per token (pandas' default parser is exact).
    Blank lines are skipped; anything else malformed raises InputError naming the file and line.
    """
    import pandas as pd

    if not data.strip():
        raise InputError(f"{path}: empty file")
    # single spaces (how PCPNet writes) parse fastest; any other whitespace gets the general separator
    for sep in (" ", r"\s+"):
        try:
            table = pd.read_csv(io.BytesIO(data), sep=sep, header=None, dtype=np.float64, engine="c").to_numpy()
        except (ValueError, pd.errors.ParserError):
            continue
        if table.ndim == 2 and table.shape[1] == columns and np.isfinite(table).all():
            return table
    raise InputError(_first_bad_line(path, data, columns))


def check_unit_normals(path: Path, normals: np.ndarray, tolerance: float) -> np.ndarray:
    """Renormalise rows whose length is within ``tolerance`` of 1; refuse zero or far-from-unit rows.

    normals: (N, 3) float64. Returns (N, 3) float64 unit rows. Lines in messages are 1-based rows.
    """
    length = np.linalg.norm(normals, axis=1)
    zero = np.flatnonzero(length == 0.0)
    if zero.size:
        raise InputError(f"{path}:{zero[0] + 1}: zero-length normal ({zero.size} such rows)")
    off = np.flatnonzero(np.abs(length - 1.0) > tolerance)
    if off.size:
        i = off[0]
        raise InputError(f"{path}:{i + 1}: normal length {length[i]:.6g} is not unit "
                         f"(tolerance {tolerance:g}; {off.size} such rows)")
    return normals / length[:, None]


def parse_pidx(path: Path, data: bytes, n_points: int) -> np.ndarray:
    """Parse a ``.pidx`` file: one zero-based point index per line, each in [0, n_points), none repeated.

    Returns (P,) int32 in file order; idx[j] = i means the j-th evaluation point is point i of the cloud.
    """
    lines = data.splitlines()
    values = []
    for number, raw in enumerate(lines, start=1):
        tokens = raw.split()
        if not tokens:
            continue
        if len(tokens) != 1:
            raise InputError(f"{path}:{number}: expected one index per line, found {len(tokens)} values")
        try:
            values.append((int(tokens[0]), number))
        except ValueError:
            raise InputError(f"{path}:{number}: not an integer index: {tokens[0].decode(errors='replace')!r}") from None
    if not values:
        raise InputError(f"{path}: empty file")
    idx = np.fromiter((v for v, _ in values), dtype=np.int64, count=len(values))
    bad = np.flatnonzero((idx < 0) | (idx >= n_points))
    if bad.size:
        value, number = values[bad[0]]
        raise InputError(f"{path}:{number}: index {value} is out of range [0, {n_points})")
    _, first, counts = np.unique(idx, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup_value = idx[first[counts > 1]][0]
        lines_of = [n for v, n in values if v == dup_value]
        raise InputError(f"{path}:{lines_of[1]}: index {dup_value} repeats line {lines_of[0]}")
    return idx.astype(np.int32)


def read_list_file(path: Path) -> list[tuple[str, int]]:
    """Shape names of a PCPNet list file with their 1-based line numbers (blank lines skipped)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{path}: cannot read list file ({exc.strerror or exc})") from None
    names = [(line.strip(), n) for n, line in enumerate(text.splitlines(), start=1) if line.strip()]
    for name, n in names:
        if any(c.isspace() for c in name) or "/" in name:
            raise InputError(f"{path}:{n}: {name!r} is not a shape name")
    return names
