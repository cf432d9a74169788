"""A corpus of bad inputs, each through the real CLI, each held to one contract: exit code of its class, exactly one
stderr line ``normals: error: ...`` (``failed UNIT: ...`` for a unit) that names the file (and its line where the
fault has one), no traceback, and nothing left behind (no output file, no temporary, no complete store).

To extend it, add an entry to a table: CLOUDS (files given to ``estimate``), PCPNET (one file of a PCPNet shape
replaced), LISTS (a list file replaced), DATASETS_FILES (a whole datasets file); the ``-p`` cases are generated
from the stages' own parameter declarations."""
import codecs
import os
import re
import typing
from pathlib import Path

import numpy as np
import pytest

from stages.app import PIPELINE, main

N = 24
RNG = np.random.default_rng(27)
POINTS = RNG.normal(size=(N, 3))
ROWS = [" ".join(f"{v:.6f}" for v in row) for row in POINTS]
TEXT = "".join(f"{row}\n" for row in ROWS)
F32 = POINTS.astype("<f4").tobytes()
XYZ_PROPS = "property float x\nproperty float y\nproperty float z\n"


def _ply(body: bytes, header: str) -> bytes:
    return header.encode() + body


def _binary_ply(body: bytes = F32, vertices: int = N, props: str = XYZ_PROPS, extra: str = "") -> bytes:
    return _ply(body, f"ply\nformat binary_little_endian 1.0\nelement vertex {vertices}\n{props}{extra}end_header\n")


def _pcd(body: bytes = F32, mode: str = "binary", points: int = N, fields: str = "x y z", size: str = "4 4 4",
         kind: str = "F F F", width: int | None = None, data_line: bool = True) -> bytes:
    header = (f"VERSION .7\nFIELDS {fields}\nSIZE {size}\nTYPE {kind}\nCOUNT 1 1 1\nWIDTH {width or points}\n"
              f"HEIGHT 1\nPOINTS {points}\n" + (f"DATA {mode}\n" if data_line else ""))
    return header.encode() + body


def _with_row(i: int, row: str) -> bytes:
    return "".join(f"{r}\n" for r in ROWS[:i] + [row] + ROWS[i + 1:]).encode()


BAD_TOKENS = {"letters": "1 x 2", "underscore": "1_000.5 0 0", "hex": "0x10 0 0", "comma decimal": "1,5 0 0",
              "double sign": "--1 0 0", "bare exponent": "1e 0 0", "nan": "nan 0 0", "inf": "0 inf 0",
              "minus inf": "0 0 -inf", "beyond float32": "1e39 0 0", "beyond float64": "0 1e400 0",
              "two columns": "1 2", "four columns": "1 2 3 4", "one column": "7"}

# name -> (file name, its bytes, or a maker of the path) for `estimate FILE`
CLOUDS: dict[str, tuple[str, typing.Any]] = {
    **{f"xyz {name}": ("c.xyz", _with_row(5, row)) for name, row in BAD_TOKENS.items()},
    "xyz empty": ("c.xyz", b""),
    "xyz blank lines only": ("c.xyz", b"\n \n\t\n"),
    "xyz utf-16": ("c.xyz", TEXT.encode("utf-16")),
    "xyz utf-16 without mark": ("c.xyz", TEXT.encode("utf-16-le")),
    "xyz utf-32": ("c.xyz", TEXT.encode("utf-32")),
    "xyz latin-1": ("c.xyz", _with_row(3, "1 2 3\xe9".encode("latin-1").decode("latin-1")).replace(
        "\xe9".encode(), b"\xe9")),
    "xyz binary": ("c.xyz", bytes(range(256)) * 4),
    "xyz NUL bytes": ("c.xyz", b"\0" * 100),
    "xyz identical points": ("c.xyz", b"1 2 3\n" * N),
    "xyz collinear points": ("c.xyz", "".join(f"{t} {2 * t} {3 * t}\n" for t in range(N)).encode()),
    "xyz one point, k too large": ("c.xyz", b"1 2 3\n"),
    "xyz directory": ("c.xyz", lambda p: p.mkdir()),
    "xyz fifo": ("c.xyz", lambda p: os.mkfifo(p)),
    "xyz link to /dev/zero": ("c.xyz", lambda p: p.symlink_to("/dev/zero")),
    "xyz link to /dev/null": ("c.xyz", lambda p: p.symlink_to("/dev/null")),
    "xyz broken link": ("c.xyz", lambda p: p.symlink_to(p.with_name("gone.xyz"))),
    "xyz missing": ("c.xyz", lambda p: None),
    "ply truncated body": ("c.ply", _binary_ply(F32[:-7])),
    "ply longer body": ("c.ply", _binary_ply(F32 + bytes(12))),
    "ply fewer vertices announced": ("c.ply", _binary_ply(vertices=N - 4)),
    "ply no end_header": ("c.ply", b"ply\nformat ascii 1.0\nelement vertex 3\n" + XYZ_PROPS.encode()),
    "ply no end_header before binary": ("c.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 24\n"
                                                 + XYZ_PROPS.encode() + b"\xff\xfe" + F32),
    "ply no format": ("c.ply", _ply(F32, f"ply\nelement vertex {N}\n{XYZ_PROPS}end_header\n")),
    "ply unknown format": ("c.ply", _ply(F32, f"ply\nformat binary_middle_endian 1.0\nelement vertex {N}\n"
                                              f"{XYZ_PROPS}end_header\n")),
    "ply not ply": ("c.ply", b"plx\nformat ascii 1.0\nend_header\n"),
    "ply no vertex element": ("c.ply", b"ply\nformat ascii 1.0\nelement face 0\n"
                                       b"property list uchar int vertex_indices\nend_header\n"),
    "ply vertex without z": ("c.ply", _binary_ply(F32[:N * 8], props="property float x\nproperty float y\n")),
    "ply element count not a number": ("c.ply", _ply(F32, f"ply\nformat binary_little_endian 1.0\nelement vertex "
                                                          f"many\n{XYZ_PROPS}end_header\n")),
    "ply property before element": ("c.ply", _ply(F32, f"ply\nformat binary_little_endian 1.0\n{XYZ_PROPS}"
                                                       f"element vertex {N}\nend_header\n")),
    "ply repeated property": ("c.ply", _binary_ply(props=XYZ_PROPS + "property float x\n")),
    "ply unknown property type": ("c.ply", _binary_ply(props=XYZ_PROPS.replace("float z", "quad z"))),
    "ply unknown header line": ("c.ply", _binary_ply(extra="colour red\n")),
    "ply list in vertex": ("c.ply", _binary_ply(props=XYZ_PROPS + "property list uchar int ids\n")),
    "ply faces cut short": ("c.ply", _binary_ply(F32 + b"\x03\x00", extra="element face 1\n"
                                                                          "property list uchar int vertex_indices\n")),
    "ply non-ascii header": ("c.ply", _ply(F32, f"ply\nformat binary_little_endian 1.0\ncomment caf\xe9\n"
                                                f"element vertex {N}\n{XYZ_PROPS}end_header\n".replace(
                                                    "\xe9", "?")).replace(b"caf?", b"caf\xe9")),
    "ply ascii fewer rows": ("c.ply", _ply(TEXT.encode()[:-30], f"ply\nformat ascii 1.0\nelement vertex {N}\n"
                                                              f"{XYZ_PROPS}end_header\n")),
    "ply ascii bad token": ("c.ply", _ply(_with_row(2, "1 y 3"), f"ply\nformat ascii 1.0\nelement vertex {N}\n"
                                                                f"{XYZ_PROPS}end_header\n")),
    "ply ascii underscore": ("c.ply", _ply(_with_row(2, "1_0 2 3"), f"ply\nformat ascii 1.0\nelement vertex {N}\n"
                                                                    f"{XYZ_PROPS}end_header\n")),
    "ply double beyond float32": ("c.ply", _binary_ply(np.where(np.arange(N * 3) == 4, 1e300, POINTS.ravel())
                                                       .astype("<f8").tobytes(),
                                                       props=XYZ_PROPS.replace("float", "double"))),
    "ply nan coordinate": ("c.ply", _binary_ply(np.where(np.arange(N * 3) == 7, np.nan, POINTS.ravel())
                                                .astype("<f4").tobytes())),
    "pcd no DATA line": ("c.pcd", _pcd(data_line=False)),
    "pcd truncated binary": ("c.pcd", _pcd(F32[:-12])),
    "pcd longer binary": ("c.pcd", _pcd(F32 + bytes(5))),
    "pcd compressed": ("c.pcd", _pcd(mode="binary_compressed")),
    "pcd no xyz": ("c.pcd", _pcd(fields="a b c")),
    "pcd field counts disagree": ("c.pcd", _pcd(size="4 4")),
    "pcd width disagrees": ("c.pcd", _pcd(width=N + 1)),
    "pcd unsupported type": ("c.pcd", _pcd(size="3 3 3")),
    "pcd ascii fewer rows": ("c.pcd", _pcd(TEXT.encode()[:-30], mode="ascii")),
    "pcd ascii bad token": ("c.pcd", _pcd(_with_row(1, "a b c"), mode="ascii")),
    "pcd ascii utf-16": ("c.pcd", _pcd(TEXT.encode("utf-16"), mode="ascii")),
    "pcd header only": ("c.pcd", b"VERSION .7\n"),
    "off truncated": ("c.off", ("OFF\n24 0 0\n" + "".join(f"{r}\n" for r in ROWS[:10])).encode()),
    "off no counts": ("c.off", b"OFF\n"),
    "off not off": ("c.off", b"NOFF?\n1 2 3\n"),
    "off utf-16": ("c.off", ("OFF\n24 0 0\n" + TEXT).encode("utf-16")),
    "stl too short": ("c.stl", bytes(40)),
    "stl truncated": ("c.stl", bytes(80) + np.uint32(4).tobytes() + bytes(120)),
    "obj unparseable": ("c.obj", b"v 1 2\nv a b c\n"),
    "obj empty": ("c.obj", b""),
    "glb garbage": ("c.glb", b"glTF\x02\x00\x00\x00garbage"),
}


def _err_lines(capsys) -> tuple[str, list[str]]:
    captured = capsys.readouterr()
    return captured.out, [line for line in captured.err.splitlines() if line.strip()]


def _nothing_left(folder: Path, before: set[str]) -> None:
    after = {p.name for p in folder.iterdir()}
    assert after == before, f"left behind: {sorted(after - before)}"


@pytest.mark.parametrize("case", sorted(CLOUDS))
def test_estimate_refuses_a_bad_cloud_in_one_line(tmp_path, capsys, case):
    name, content = CLOUDS[case]
    path = tmp_path / name
    if callable(content):
        content(path)
    else:
        path.write_bytes(content)
    before = {p.name for p in tmp_path.iterdir()}
    code = main(["estimate", str(path), "--k", "8", "--out", str(tmp_path / "o.xyz")])
    out, err = _err_lines(capsys)
    assert code == 1 and len(err) == 1 and out == "", (code, err, out)
    assert err[0].startswith(f"normals: error: {path}"), err
    assert "Traceback" not in err[0] and "internal error" not in err[0]
    if "no such file" in err[0]:  # only what is not there is called so
        assert not path.exists()
    _nothing_left(tmp_path, before)


SHAPE = "s100k"
NORMALS = POINTS / np.linalg.norm(POINTS, axis=1, keepdims=True)
NORMAL_ROWS = [" ".join(f"{v:.6f}" for v in row) for row in NORMALS]
PIDX_ROWS = [str(i) for i in range(0, N, 3)]


def _lines(rows: list[str], i: int, row: str) -> bytes:
    return "".join(f"{r}\n" for r in rows[:i] + [row] + rows[i + 1:]).encode()


# name -> (suffix of the replaced file, bytes or a maker, the expected line of the message, or None)
PCPNET: dict[str, tuple[str, typing.Any, int | None]] = {
    **{f"xyz {name}": (".xyz", _lines(ROWS, 4, row), 5) for name, row in BAD_TOKENS.items()},
    **{f"normals {name}": (".normals", _lines(NORMAL_ROWS, 6, row), 7) for name, row in BAD_TOKENS.items()},
    "normals zero": (".normals", _lines(NORMAL_ROWS, 2, "0 0 0"), 3),
    "normals zero after blank lines": (".normals", b"\n\n" + _lines(NORMAL_ROWS, 2, "0 0 0"), 5),
    "normals not unit": (".normals", _lines(NORMAL_ROWS, 9, "0 0 3"), 10),
    "normals too few": (".normals", "".join(f"{r}\n" for r in NORMAL_ROWS[:-2]).encode(), None),
    "pidx underscore": (".pidx", _lines(PIDX_ROWS, 1, "1_2"), 2),
    "pidx float": (".pidx", _lines(PIDX_ROWS, 2, "2.0"), 3),
    "pidx hex": (".pidx", _lines(PIDX_ROWS, 0, "0x3"), 1),
    "pidx negative": (".pidx", _lines(PIDX_ROWS, 3, "-1"), 4),
    "pidx out of range": (".pidx", _lines(PIDX_ROWS, 3, str(N)), 4),
    "pidx huge": (".pidx", _lines(PIDX_ROWS, 3, str(10 ** 40)), 4),
    "pidx repeated": (".pidx", _lines(PIDX_ROWS, 4, PIDX_ROWS[0]), 5),
    "pidx two per line": (".pidx", _lines(PIDX_ROWS, 1, "1 2"), 2),
    "pidx arabic digits": (".pidx", _lines(PIDX_ROWS, 1, "\u0661\u0662"), None),
    "pidx empty": (".pidx", b"", None),
    "pidx utf-16": (".pidx", "".join(f"{r}\n" for r in PIDX_ROWS).encode("utf-16"), None),
    "xyz fifo": (".xyz", lambda p: os.mkfifo(p), None),
    "normals link to /dev/zero": (".normals", lambda p: p.symlink_to("/dev/zero"), None),
    "pidx directory": (".pidx", lambda p: p.mkdir(), None),
}


def _pcpnet_set(root: Path, replaced: dict[str, typing.Any], test_list: typing.Any = None) -> None:
    root.mkdir()
    files = {f"{SHAPE}.xyz": TEXT.encode(), f"{SHAPE}.normals": "".join(f"{r}\n" for r in NORMAL_ROWS).encode(),
             f"{SHAPE}.pidx": "".join(f"{r}\n" for r in PIDX_ROWS).encode(), "test.txt": f"{SHAPE}\n".encode(),
             **replaced}
    for name, content in files.items():
        if callable(content):
            content(root / name)
        else:
            (root / name).write_bytes(content)


def _pcpnet_manifest(tmp_path: Path) -> Path:
    manifest = tmp_path / "p.yaml"
    manifest.write_text(f"datasets:\n  p:\n    kind: pcpnet_dir\n    root: {tmp_path / 'data'}\n    train: []\n"
                        "    test: {None: test.txt}\n")
    return manifest


@pytest.mark.parametrize("case", sorted(PCPNET))
def test_source_refuses_a_bad_pcpnet_file_in_one_line(tmp_path, capsys, case):
    suffix, content, line = PCPNET[case]
    path = tmp_path / "data" / f"{SHAPE}{suffix}"
    _pcpnet_set(tmp_path / "data", {path.name: content})
    code = main(["run", "--manifest", str(_pcpnet_manifest(tmp_path)), "--dataset", "p", "--only", "source",
                 "--cache", str(tmp_path / "cache"), "--scheduler", "sync", "--quiet"])
    _, err = _err_lines(capsys)
    assert code == 1 and len(err) == 1, (code, err)
    where = f"{path}:{line}: " if line is not None else f"{path}"
    assert err[0].startswith(f"failed source:p/{SHAPE}: {where}"), err
    assert not list((tmp_path / "cache" / "stores" / "source").glob("*/_complete.json"))


# name -> the test list's bytes or a maker; its message after the list's path
LISTS: dict[str, tuple[typing.Any, str]] = {
    "empty": (b"", ": names no shapes (an empty list file)"),
    "blank": (b"\n   \n", ": names no shapes (an empty list file)"),
    "utf-16": (f"{SHAPE}\n".encode("utf-16"), ": UTF-16 text (expected ASCII)"),
    "latin-1": (b"caf\xe9\n", ":1: byte 0xe9 is not UTF-8 text (expected ASCII)"),
    "a path": (b"../s100k\n", ":1: '../s100k' is not a shape name"),
    "a space": (b"s 100k\n", ":1: 's 100k' is not a shape name"),
    "fifo": (lambda p: os.mkfifo(p), ": is a FIFO (named pipe) (expected a list file)"),
    "device": (lambda p: p.symlink_to("/dev/zero"), ": is a character device (expected a list file)"),
    "directory": (lambda p: p.mkdir(), ": is a directory (expected a list file)"),
}


@pytest.mark.parametrize("case", sorted(LISTS))
def test_a_bad_list_stops_the_plan_in_one_line(tmp_path, capsys, case):
    content, message = LISTS[case]
    _pcpnet_set(tmp_path / "data", {"test.txt": content})
    code = main(["plan", "--manifest", str(_pcpnet_manifest(tmp_path)), "--dataset", "p",
                 "--cache", str(tmp_path / "cache")])
    _, err = _err_lines(capsys)
    assert code == 2 and err == [f"normals: error: {tmp_path / 'data' / 'test.txt'}{message}"], err


# name -> (the datasets file's bytes or a maker, a regex of its message after "normals: error: ")
DATASETS_FILES: dict[str, tuple[typing.Any, str]] = {
    "utf-16": ("datasets: {}\n".encode("utf-16"), r"\S+/d\.yaml: UTF-16 text \(expected UTF-8\)"),
    "utf-16 big-endian": (codecs.BOM_UTF16_BE + "datasets: {}\n".encode("utf-16-be"),
                          r"\S+/d\.yaml: UTF-16 text \(expected UTF-8\)"),
    "latin-1": (b"# \xe9\ndatasets: {}\n", r"\S+/d\.yaml:1: byte 0xe9 is not UTF-8 text"),
    "not yaml": (b"datasets: [\n", r"d\.yaml:\d+: invalid YAML .*"),
    "a list": (b"- a\n", r"d\.yaml:1: a manifest must be a mapping .*"),
    "unknown key": (b"dataset: {}\n", r"d\.yaml:1: unknown top-level key 'dataset' .*"),
    "no kind": (b"datasets:\n  x: {root: .}\n", r"d\.yaml:2: dataset 'x' needs a 'kind' .*"),
    "unknown kind": (b"datasets:\n  x: {kind: cloud}\n", r"d\.yaml:2: dataset 'x' has unknown kind 'cloud' .*"),
    "params not a mapping": (b"datasets:\n  x: {kind: generated, params: 3}\n", r"d\.yaml:2: dataset 'x': params .*"),
    "params unknown stage": (b"datasets:\n  x: {kind: generated, params: {knnn: {k: 3}}}\n",
                             r"d\.yaml:2: dataset 'x' params: unknown stage 'knnn' .*"),
    "params bool for int": (b"datasets:\n  x: {kind: generated, params: {knn: {k: true}}}\n",
                            r"d\.yaml:2: dataset 'x' params: knn\.k must be an int; got True"),
    "params huge seed": (b"datasets:\n  x: {kind: generated, params: {train: {seed: 99999999999999999999}}}\n",
                         r"d\.yaml:2: dataset 'x' params: train\.seed must be <= \d+; got 99999999999999999999"),
    "fifo": (lambda p: os.mkfifo(p), r"\S+/d\.yaml: is a FIFO \(named pipe\) \(expected a YAML datasets file\)"),
    "device": (lambda p: p.symlink_to("/dev/zero"),
               r"\S+: is a character device \(expected a YAML datasets file\)"),  # the link resolved
    "directory": (lambda p: p.mkdir(), r"\S+/d\.yaml: is a directory \(expected a YAML datasets file\)"),
}


@pytest.mark.parametrize("case", sorted(DATASETS_FILES))
def test_a_bad_datasets_file_is_a_setup_error_in_one_line(tmp_path, capsys, case):
    content, pattern = DATASETS_FILES[case]
    path = tmp_path / "d.yaml"
    if callable(content):
        content(path)
    else:
        path.write_bytes(content)
    code = main(["plan", "--manifest", str(path), "--dataset", "x", "--cache", str(tmp_path / "cache")])
    _, err = _err_lines(capsys)
    assert code == 2 and len(err) == 1 and re.fullmatch("normals: error: " + pattern, err[0]), err


def _bad_values(annotation, field) -> list:
    """Values the declaration refuses: for an int, a bool, a float, a string and what its bounds exclude."""
    base = typing.get_args(annotation)[0] if typing.get_origin(annotation) is typing.Union else annotation
    if base is not int:
        return []
    bounds = {type(m).__name__: m for m in field.metadata}
    values = [True, 2.5, "'7'"]
    if "Ge" in bounds:
        values.append(bounds["Ge"].ge - 1)
    if "Le" in bounds:
        values.append(bounds["Le"].le + 1)
    return values


P_CASES = [(stage.name, name, value) for stage in PIPELINE.stages
           for name, field in stage.params.model_fields.items() for value in _bad_values(field.annotation, field)]


@pytest.fixture(scope="module")
def mesh_manifest(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("meshes")
    (folder / "tet.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    manifest = folder / "m.yaml"
    manifest.write_text(f"datasets:\n  m:\n    kind: mesh_dir\n    root: {folder}\n    points: 200\n    pidx: 20\n")
    return manifest


def test_the_generated_p_corpus_covers_every_int_parameter():
    assert len(P_CASES) >= 60 and {s for s, _, _ in P_CASES} >= {"knn", "train", "queries", "global_sampling"}


@pytest.mark.parametrize("stage, name, value", P_CASES, ids=[f"{s}.{n}={v}" for s, n, v in P_CASES])
def test_a_p_value_its_declaration_refuses_stops_the_plan(tmp_path, capsys, mesh_manifest, stage, name, value):
    code = main(["plan", "--manifest", str(mesh_manifest), "--dataset", "m", "--cache", str(tmp_path / "cache"),
                 "-p", f"{stage}.{name}={value}"])
    _, err = _err_lines(capsys)
    assert code == 2 and len(err) == 1, err
    assert re.fullmatch(rf"normals: error: -p {stage}\.{name}=\S+: {stage}\.{name} must be .*; got .*", err[0]), err
