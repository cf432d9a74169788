"""Strict readers for cloud and mesh files whose header announces what the body holds: PLY (ascii and binary, read
here rather than by trimesh, which accepts a body shorter or longer than its header says), PCD, and the count checks
of OFF and binary STL. Each refuses a file whose header and body disagree with one line naming the file and both
counts.

read_ply(path, data) / read_pcd(path, data) -> points (N,3) float64 (not yet range-checked);
check_stl / check_off(path, data) raise InputError or return None. ``stages.formats.cloud_io`` registers them under
their suffixes.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from stages.formats.pcpnet_io import parse_float_table, text_problem

_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 4): "<i4", ("U", 4): "<u4", ("I", 2): "<i2", ("U", 2): "<u2",
              ("I", 1): "i1", ("U", 1): "u1"}
_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4", "float": "f4",
              "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2", "int32": "i4",
              "uint32": "u4", "float32": "f4", "float64": "f8"}
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}

# A header is a few dozen lines; one that has not ended by here is a body read as a header (its last line missing).
HEADER_LIMIT = 1 << 20


def _header_lines(data: bytes, last: bytes, path: Path, kind: str):
    """Yield (line number, text, offset just past the line) of a header up to and including the line ``last``,
    within the first HEADER_LIMIT bytes."""
    offset = number = 0
    missing = f"{path}: {kind} header has no {last.decode()} line"
    while True:
        end = data.find(b"\n", offset, HEADER_LIMIT)
        if end < 0:
            raise InputError(missing + (f" in its first {HEADER_LIMIT >> 20} MiB" if len(data) > HEADER_LIMIT else ""))
        raw = data[offset:end]
        offset, number = end + 1, number + 1
        try:
            text = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            if number == 1:
                raise InputError(f"{path}:1: {kind} header line is not ASCII text") from None
            # the binary body follows a header whose last line is missing
            raise InputError(f"{missing} (line {number} is binary data, not header text)") from None
        yield number, text, offset
        if text.split()[:1] == [last.decode()]:
            return


class _PlyElement:
    def __init__(self, name: str, count: int):
        self.name, self.count = name, count
        self.props: list[tuple[str, str, str | None]] = []  # (name, value type, list count type or None)

    def fixed_dtype(self, order: str) -> np.dtype | None:
        """The row dtype when every property is a scalar; None when a list makes rows vary."""
        if any(count is not None for _, _, count in self.props):
            return None
        return np.dtype([(name, order + kind) for name, kind, _ in self.props])


def _ply_header(path: Path, data: bytes) -> tuple[str, list[_PlyElement], int, int]:
    """(format, elements, body offset, header line count) of a PLY file; InputError for any malformed line."""
    lines = _header_lines(data, b"end_header", path, "PLY")
    if next(lines)[1] != "ply":
        raise InputError(f"{path}: not a PLY file (no 'ply' first line)")
    fmt, elements = None, []
    for number, text, offset in lines:
        words = text.split()
        where = f"{path}:{number}"
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if len(words) != 3 or words[1] not in _PLY_FORMATS:
                raise InputError(f"{where}: unknown PLY format {' '.join(words[1:])!r}")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise InputError(f"{where}: expected 'element NAME COUNT', found {text!r}")
            elements.append(_PlyElement(words[1], int(words[2])))
        elif words[0] == "property":
            if not elements:
                raise InputError(f"{where}: PLY property before any element")
            if words[-1] in [name for name, _, _ in elements[-1].props]:
                raise InputError(f"{where}: PLY property {words[-1]!r} repeats in element {elements[-1].name!r}")
            if len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1].props.append((words[2], _PLY_TYPES[words[1]], None))
            elif len(words) == 5 and words[1] == "list" and words[2] in _PLY_TYPES and words[3] in _PLY_TYPES:
                elements[-1].props.append((words[4], _PLY_TYPES[words[3]], _PLY_TYPES[words[2]]))
            else:
                raise InputError(f"{where}: unknown PLY property {text!r}")
        elif words[0] == "end_header":
            if fmt is None:
                raise InputError(f"{path}: PLY header has no format line")
            return fmt, elements, offset, number
        else:
            raise InputError(f"{where}: unknown PLY header line {text!r}")
    raise AssertionError("unreachable: _header_lines ends at end_header or raises")


def _binary_list_rows_size(data: bytes, start: int, element: _PlyElement, order: str) -> int | None:
    """Bytes taken by ``element``'s rows from ``start``, walking their list counts; None if the body ends inside."""
    if len(element.props) == 1:
        # the usual face element, one list whose rows all have the same length (triangles): one strided read
        _, kind, count_kind = element.props[0]
        if start + np.dtype(count_kind).itemsize <= len(data):
            first = np.frombuffer(data, order + count_kind, 1, start)
            stride = first.itemsize + int(first[0]) * np.dtype(kind).itemsize
            if start + element.count * stride <= len(data):
                counts = np.ndarray((element.count,), order + count_kind, data, start, (stride,))
                if (counts == first[0]).all():
                    return element.count * stride
    offset = start
    for _ in range(element.count):
        for _, kind, count_kind in element.props:
            size = np.dtype(kind).itemsize
            if count_kind is not None:
                count_size = np.dtype(count_kind).itemsize
                if offset + count_size > len(data):
                    return None
                items = int(np.frombuffer(data, order + count_kind, 1, offset)[0])
                offset, size = offset + count_size, size * items
            offset += size
            if offset > len(data):
                return None
    return offset - start


def _counts(elements: list[_PlyElement]) -> str:
    return ", ".join(f"element {e.name} {e.count}" for e in elements)


def _holds(path: Path, announced: str, body: str, size: int, itemsize: int) -> InputError:
    """The error for a binary body of ``size`` bytes of ``itemsize``-byte rows that disagrees with its header."""
    whole, extra = divmod(size, itemsize)
    return InputError(f"{path}: {announced}, the {body} holds {whole}"
                      + (f" and {extra} bytes more" if extra else "") + f" ({itemsize} bytes each)")


def read_ply(path: Path, data: bytes) -> np.ndarray:
    fmt, elements, offset, header_lines = _ply_header(path, data)
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise InputError(f"{path}: PLY header has no vertex element"
                         + (f", only {_counts(elements)}" if elements else " (no elements at all)"))
    names = [name for name, _, _ in vertex.props]
    if not {"x", "y", "z"} <= set(names):
        raise InputError(f"{path}: PLY vertex properties {names} have no x y z")
    if fmt == "ascii":
        return _read_ply_ascii(path, data[offset:], elements, vertex, header_lines)
    order = _PLY_FORMATS[fmt]
    if vertex.fixed_dtype(order) is None:
        raise InputError(f"{path}: PLY vertex element has a list property (unsupported)")
    position, start = offset, None
    for element in elements:
        dtype = element.fixed_dtype(order)
        if element is vertex:
            start = position
            available = max(0, len(data) - position)
            needed = element.count * dtype.itemsize
            # a vertex-only file's surplus is counted in vertices too; after other elements, in bytes below
            if available < needed or (len(elements) == 1 and available > needed):
                raise _holds(path, f"PLY header announces {element.count} vertices", f"{fmt} body", available,
                             dtype.itemsize)
        size = (element.count * dtype.itemsize if dtype is not None
                else _binary_list_rows_size(data, position, element, order))
        if size is None or position + size > len(data):
            raise InputError(f"{path}: PLY body ends inside element {element.name!r} (header announces "
                             f"{_counts(elements)})")
        position += size
    if position != len(data):
        raise InputError(f"{path}: PLY header announces {_counts(elements)}, the body holds "
                         f"{len(data) - position} bytes more")
    records = np.frombuffer(data, vertex.fixed_dtype(order), vertex.count, start)
    return np.stack([records[a].astype(np.float64) for a in "xyz"], axis=1)


def _read_ply_ascii(path: Path, body: bytes, elements: list[_PlyElement], vertex: _PlyElement,
                    header_lines: int) -> np.ndarray:
    # ascii PLY: one line per element row, in the header's element order (blank lines are not rows)
    lines = body.splitlines(keepends=True)
    numbers = [i for i, line in enumerate(lines) if line.strip()]
    total = sum(e.count for e in elements)
    if len(numbers) != total:
        announced = f"{vertex.count} vertices" if len(elements) == 1 else f"{total} rows ({_counts(elements)})"
        raise InputError(f"{path}: PLY header announces {announced}, the ascii body holds {len(numbers)} rows")
    first = sum(e.count for e in elements[:elements.index(vertex)])
    if vertex.count == 0:
        return np.empty((0, 3))
    rows = numbers[first:first + vertex.count]
    table = parse_float_table(path, b"".join(lines[rows[0]:rows[-1] + 1]), columns=len(vertex.props),
                              first_line=header_lines + rows[0] + 1)
    names = [name for name, _, _ in vertex.props]
    return table[:, [names.index(a) for a in "xyz"]]


def read_pcd(path: Path, data: bytes) -> np.ndarray:
    header: dict[str, list[str]] = {}
    for header_lines, line, offset in _header_lines(data, b"DATA", path, "PCD"):
        if line and not line.startswith("#"):
            key, *values = line.split()
            header[key.upper()] = values
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        size = int(header["WIDTH"][0]) * int(header["HEIGHT"][0]) if "WIDTH" in header else None
        n = int(header["POINTS"][0]) if "POINTS" in header else size
        mode = header["DATA"][0].lower()
    except (KeyError, ValueError, IndexError, TypeError):
        raise InputError(f"{path}: PCD header lacks FIELDS / SIZE / TYPE / WIDTH / POINTS / DATA") from None
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise InputError(f"{path}: PCD header has {len(fields)} FIELDS but {len(sizes)} SIZE, {len(types)} TYPE, "
                         f"{len(counts)} COUNT values")
    if size is not None and size != n:
        raise InputError(f"{path}: PCD header announces POINTS {n} but WIDTH x HEIGHT = {size}")
    if not {"x", "y", "z"} <= set(fields):
        raise InputError(f"{path}: PCD fields {fields} have no x y z")
    columns = [f if c == 1 else None for f, c in zip(fields, counts)]
    if mode == "ascii":
        problem = text_problem(path, data[offset:])
        if problem is not None:
            raise InputError(problem)
        rows = sum(1 for line in data[offset:].splitlines() if line.strip())
        if rows != n:
            raise InputError(f"{path}: PCD header announces {n} points, the ascii data holds {rows} rows")
        table = parse_float_table(path, data[offset:], columns=sum(counts), first_line=header_lines + 1)
        starts = np.cumsum([0] + counts[:-1])
        return np.stack([table[:, starts[fields.index(a)]] for a in "xyz"], axis=1)
    if mode != "binary":
        raise InputError(f"{path}: PCD DATA {mode} is not supported (use ascii or binary)")
    try:
        dtype = np.dtype([(name or f"_pad{i}", _PCD_TYPES[(t.upper(), s)], (c,) if c > 1 else ())
                          for i, (name, t, s, c) in enumerate(zip(columns, types, sizes, counts))])
    except KeyError:
        raise InputError(f"{path}: unsupported PCD field types {types} / sizes {sizes}") from None
    if len(data) - offset != n * dtype.itemsize:
        raise _holds(path, f"PCD header announces {n} points", "binary data", len(data) - offset, dtype.itemsize)
    records = np.frombuffer(data, dtype=dtype, count=n, offset=offset)
    return np.stack([records[a].astype(np.float64) for a in "xyz"], axis=1)


def check_stl(path: Path, data: bytes) -> None:
    """A binary STL's triangle count (bytes 80-84) against its size; an ASCII one (``solid ...``) is left to trimesh."""
    expected = 84 + 50 * int(np.frombuffer(data, "<u4", 1, 80)[0]) if len(data) >= 84 else None
    if data[:5].lower() == b"solid" and len(data) != expected:
        return
    if expected is None:
        raise InputError(f"{path}: STL file of {len(data)} bytes is shorter than a binary STL header (84 bytes)")
    if len(data) != expected:
        raise _holds(path, f"STL header announces {(expected - 84) // 50} triangles", "binary body",
                     len(data) - 84, 50)


def check_off(path: Path, data: bytes) -> None:
    """An OFF file's vertex and face counts against its rows (trimesh reads a short file without a word)."""
    problem = text_problem(path, data)
    if problem is not None:
        raise InputError(problem)
    rows = [row for row in (line.split(b"#")[0].split() for line in data.splitlines()) if row]
    if not rows or not rows[0][0].endswith(b"OFF"):
        raise InputError(f"{path}: not an OFF file (no OFF first line)")
    # the counts follow OFF on its own line or on the next one
    head, body = (rows[0][1:], rows[1:]) if len(rows[0]) > 1 else (rows[1] if len(rows) > 1 else [], rows[2:])
    try:
        vertices, faces = int(head[0]), int(head[1])
    except (IndexError, ValueError):
        raise InputError(f"{path}: OFF header lacks its vertex and face counts") from None
    if len(body) != vertices + faces:
        raise InputError(f"{path}: OFF header announces {vertices} vertices and {faces} faces "
                         f"({vertices + faces} rows), the body holds {len(body)} rows")
