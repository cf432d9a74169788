"""Strict readers for PCPNet-format text files: ``.xyz`` / ``.normals`` (N rows of 3 floats) and ``.pidx``.

The fast path parses with pandas' C reader (measured fastest of numpy.loadtxt, pandas and np.fromstring on a 100k
file: see ``benchmarks/ingest.py``); only when it reports a problem does a line-by-line scan find the first bad line,
so every error is one line ``file:line: problem`` and good files pay nothing for the precision.
"""
from __future__ import annotations

import codecs
import io
import itertools
import math
import re
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.files import read_regular

# Every stored cloud is float32: a finite float64 beyond this would become inf on the cast.
FLOAT32_MAX = float(np.finfo(np.float32).max)
# A list file names shapes, a few dozen bytes a line: 16 MiB is some 500 000 names, beyond any benchmark.
LIST_LIMIT = 16 << 20
# An index as every reader writes one: ASCII digits (Python's int() also reads "12_3" and other scripts' digits)
_INDEX = re.compile(rb"[+-]?[0-9]+")
# The 4-byte marks first: UTF-32-LE's mark begins with UTF-16-LE's.
_BOMS = ((codecs.BOM_UTF32_LE, "UTF-32"), (codecs.BOM_UTF32_BE, "UTF-32"), (codecs.BOM_UTF16_LE, "UTF-16"),
         (codecs.BOM_UTF16_BE, "UTF-16"))


def text_problem(path: Path, data: bytes) -> str | None:
    """``path: <encoding> text (expected ASCII)`` when ``data`` is not ASCII/UTF-8 text, else None.

    Called where a parse failed (and by the small list files always), so good files pay nothing for it."""
    for bom, name in _BOMS:
        if data.startswith(bom):
            return f"{path}: {name} text (expected ASCII)"
    if b"\0" in data:
        # UTF-16 without a byte-order mark puts a zero byte beside every ASCII character
        zeros = data[:4096].count(b"\0") / max(1, len(data[:4096]))
        return f"{path}: {'UTF-16' if 0.3 < zeros < 0.7 else 'binary'} data, not text (expected ASCII)"
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        return f"{path}:{line}: byte 0x{data[exc.start]:02x} is not UTF-8 text (expected ASCII)"
    return None


def strip_utf8_bom(data: bytes) -> bytes:
    """``data`` without a leading UTF-8 byte-order mark (Windows editors write one; the text is still ASCII)."""
    return data[len(codecs.BOM_UTF8):] if data.startswith(codecs.BOM_UTF8) else data


def _first_bad_line(path: Path, data: bytes, columns: int, first_line: int) -> str:
    """Describe the first line that is not ``columns`` finite float32-range floats (slow, only called on failure)."""
    problem = text_problem(path, data)
    if problem is not None:
        return problem
    for number, raw in enumerate(data.splitlines(), start=first_line):
        tokens = raw.split()
        if not tokens:
            continue
        if len(tokens) != columns:
            return f"{path}:{number}: expected {columns} columns, found {len(tokens)}"
        for column, token in enumerate(tokens, start=1):
            text = token.decode("utf-8", errors="replace")
            try:
                if b"_" in token:  # Python's float() reads 1_000.5; no cloud format or other reader does
                    raise ValueError(text)
                value = float(token)
            except ValueError:
                return f"{path}:{number}: column {column} is not a number: {text!r}"
            if math.isnan(value) or (math.isinf(value) and "inf" in text.lower()):
                return f"{path}:{number}: column {column} is not finite: {text!r}"
            if not abs(value) <= FLOAT32_MAX:  # also 1e400, which float() reads as inf
                return f"{path}:{number}: column {column} value {text} is beyond float32 range"
    return f"{path}: unreadable as {columns}-column text"


def parse_float_table(path: Path, data: bytes, columns: int = 3, first_line: int = 1) -> np.ndarray:
    """Parse whitespace-separated rows of ``columns`` finite floats within float32 range.

    Returns (N, columns) float64, the same values as ``float()`` per token (pandas' default parser is exact).
    Blank lines are skipped; anything else malformed raises InputError naming the file and line, counting the
    first line of ``data`` as ``first_line`` (a body after a header).
    """
    import pandas as pd

    data = strip_utf8_bom(data)
    if not data.strip():
        raise InputError(f"{path}: empty file" if first_line == 1 else f"{path}: no data after the header")
    # single spaces (how PCPNet writes) parse fastest; any other whitespace gets the general separator
    for sep in (" ", r"\s+"):
        try:
            table = pd.read_csv(io.BytesIO(data), sep=sep, header=None, dtype=np.float64, engine="c").to_numpy()
        except (ValueError, pd.errors.ParserError):
            continue
        if table.ndim == 2 and table.shape[1] == columns and (np.abs(table) <= FLOAT32_MAX).all():
            return table
    raise InputError(_first_bad_line(path, data, columns, first_line))


def line_of_row(data: bytes, row: int, first_line: int = 1) -> int:
    """The line of ``data`` (the first counted as ``first_line``) that holds table row ``row`` (0-based), blank lines
    skipped as ``parse_float_table`` skips them. Only for error messages: it scans the lines."""
    rows = (n for n, line in enumerate(data.splitlines(), start=first_line) if line.strip())
    return next(itertools.islice(rows, row, None), first_line + row)


def check_unit_normals(path: Path, normals: np.ndarray, tolerance: float, data: bytes = b"") -> np.ndarray:
    """Renormalise rows whose length is within ``tolerance`` of 1; refuse zero or far-from-unit rows.

    normals: (N, 3) float64, parsed from ``data`` (the file's bytes, for the line numbers of messages; without them
    a message counts rows). Returns (N, 3) float64 unit rows.
    """
    length = np.linalg.norm(normals, axis=1)
    zero = np.flatnonzero(length == 0.0)
    if zero.size:
        raise InputError(f"{path}:{line_of_row(data, zero[0])}: zero-length normal ({zero.size} such rows)")
    off = np.flatnonzero(np.abs(length - 1.0) > tolerance)
    if off.size:
        i = off[0]
        raise InputError(f"{path}:{line_of_row(data, i)}: normal length {length[i]:.6g} is not unit "
                         f"(tolerance {tolerance:g}; {off.size} such rows)")
    return normals / length[:, None]


def parse_pidx(path: Path, data: bytes, n_points: int) -> np.ndarray:
    """Parse a ``.pidx`` file: one zero-based point index per line, each in [0, n_points), none repeated.

    Returns (P,) int32 in file order; idx[j] = i means the j-th evaluation point is point i of the cloud.
    """
    data = strip_utf8_bom(data)
    values = []
    for number, raw in enumerate(data.splitlines(), start=1):
        tokens = raw.split()
        if not tokens:
            continue
        if len(tokens) == 1 and _INDEX.fullmatch(tokens[0]):
            values.append((int(tokens[0]), number))
            continue
        problem = text_problem(path, data)
        if problem is not None:
            raise InputError(problem)
        if len(tokens) != 1:
            raise InputError(f"{path}:{number}: expected one index per line, found {len(tokens)} values")
        raise InputError(f"{path}:{number}: not an integer index: {tokens[0].decode(errors='replace')!r}")
    if not values:
        raise InputError(f"{path}: empty file")
    # checked on the Python ints, before an index too large for int64 could overflow the array
    bad = next(((v, number) for v, number in values if not 0 <= v < n_points), None)
    if bad is not None:
        raise InputError(f"{path}:{bad[1]}: index {bad[0]} is out of range [0, {n_points})")
    idx = np.fromiter((v for v, _ in values), dtype=np.int64, count=len(values))
    _, first, counts = np.unique(idx, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup_value = idx[first[counts > 1]][0]
        lines_of = [n for v, n in values if v == dup_value]
        raise InputError(f"{path}:{lines_of[1]}: index {dup_value} repeats line {lines_of[0]}")
    return idx.astype(np.int32)


def read_list_file(path: Path) -> list[tuple[str, int]]:
    """Shape names of a PCPNet list file with their 1-based line numbers (blank lines skipped); a file that is not
    regular or holds more than LIST_LIMIT bytes is refused before it is read."""
    data = strip_utf8_bom(read_regular(path, InputError, "a list file", limit=LIST_LIMIT))
    problem = text_problem(path, data)
    if problem is not None:
        raise InputError(problem)
    names = [(line.strip(), n) for n, line in enumerate(data.decode("utf-8").splitlines(), start=1) if line.strip()]
    for name, n in names:
        # a name becomes a file name beside the list: no separators, no spaces, nothing unprintable
        if any(c.isspace() or not c.isprintable() for c in name) or "/" in name or "\\" in name or name in (".", ".."):
            raise InputError(f"{path}:{n}: {name!r} is not a shape name")
    return names
