"""Malformed inputs through the real CLI: each gives exactly one stderr line with its precise message, the exit code
of its class (pipeline/errors.py) and no complete store (or output file) for the failing unit; tracebacks only for
internal errors, and only under --debug.

Every file is generated here from a good 20-point cloud and then damaged one way."""
import codecs
import errno
import os
import re
from pathlib import Path

import numpy as np
import pytest

import pipeline.store
import stages.commands.estimate
import stages.dag.source
from pipeline.cli import build_parser
from stages.app import main

N = 20
SHAPE = "s100k"


def _good_cloud(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    points = rng.normal(size=(N, 3))
    normals = rng.normal(size=(N, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return points, normals, rng.permutation(N)[: N // 2]


def _lines(array: np.ndarray, fmt: str = "%.6f") -> list[str]:
    return [" ".join(fmt % v for v in np.atleast_1d(row)) for row in array]


def _write_set(root: Path, files: dict[str, list[str] | bytes | str | None], train: list[str] | None = None) -> None:
    """A PCPNet folder holding SHAPE's good files, with ``files`` (suffix or list-file name -> lines, raw bytes,
    ``"dir"`` for a folder in its place, or None for absent) replacing them."""
    content = {".xyz": XYZ, ".normals": NORMALS, ".pidx": PIDX,
               "train.txt": train or [SHAPE], "test.txt": [SHAPE], **files}
    root.mkdir()
    for name, body in content.items():
        path = root / (f"{SHAPE}{name}" if name.startswith(".") else name)
        if isinstance(body, list):
            path.write_text("".join(f"{line}\n" for line in body))
        elif isinstance(body, bytes):
            path.write_bytes(body)
        elif body == "dir":
            path.mkdir()


def _manifest(tmp_path: Path, root: Path, train_lists: str = "[train.txt]") -> Path:
    path = tmp_path / "m.yaml"
    path.write_text(f"datasets:\n  bad:\n    kind: pcpnet_dir\n    root: {root}\n    train: {train_lists}\n"
                    f"    test: {{None: test.txt}}\n")
    return path


def _run(tmp_path: Path, capsys, only: str, *extra: str,
         train_lists: str = "[train.txt]") -> tuple[int, list[str], str]:
    manifest = _manifest(tmp_path, tmp_path / "data", train_lists)
    code = main(["run", "--manifest", str(manifest), "--dataset", "bad", "--only", only,
                 "--cache", str(tmp_path / "cache"), "--scheduler", "sync", *extra])
    out, err = capsys.readouterr()
    return code, [line for line in err.splitlines() if line.strip()], out


def _complete(tmp_path: Path, stage: str) -> list[Path]:
    return list((tmp_path / "cache" / "stores" / stage).glob("*.zarr/_complete.json"))


def _set(i: int, value: str):
    def edit(lines: list[str]) -> list[str]:
        return lines[:i] + [value] + lines[i + 1:]
    return edit


POINTS, GOOD_NORMALS, GOOD_PIDX = _good_cloud(np.random.default_rng(0))
XYZ, NORMALS, PIDX = _lines(POINTS), _lines(GOOD_NORMALS), _lines(GOOD_PIDX, "%d")
U16 = codecs.BOM_UTF16_LE + "".join(f"{line}\n" for line in XYZ).encode("utf-16-le")

# case -> (files replaced, the message after "failed source:bad/s100k: " with {root} the data folder)
SOURCE_CASES = {
    "empty xyz": ({".xyz": []}, "{root}/s100k.xyz: empty file"),
    "wrong column count": ({".xyz": _set(3, "1 2")(XYZ)}, "{root}/s100k.xyz:4: expected 3 columns, found 2"),
    "non-number": ({".xyz": _set(5, "1 x 2")(XYZ)}, "{root}/s100k.xyz:6: column 2 is not a number: 'x'"),
    "nan": ({".xyz": _set(0, "nan 0 0")(XYZ)}, "{root}/s100k.xyz:1: column 1 is not finite: 'nan'"),
    "inf": ({".normals": _set(2, "0 0 -Infinity")(NORMALS)},
            "{root}/s100k.normals:3: column 3 is not finite: '-Infinity'"),
    "beyond float32": ({".xyz": _set(2, "2e200 1 1")(XYZ)},
                       "{root}/s100k.xyz:3: column 1 value 2e200 is beyond float32 range"),
    "beyond float64 too": ({".normals": _set(4, "0 1e400 0")(NORMALS)},
                           "{root}/s100k.normals:5: column 2 value 1e400 is beyond float32 range"),
    "utf-16 xyz": ({".xyz": U16}, "{root}/s100k.xyz: UTF-16 text (expected ASCII)"),
    "utf-16 without a mark": ({".xyz": U16[2:]}, "{root}/s100k.xyz: UTF-16 data, not text (expected ASCII)"),
    "utf-32 normals": ({".normals": "".join(f"{x}\n" for x in NORMALS).encode("utf-32")},
                       "{root}/s100k.normals: UTF-32 text (expected ASCII)"),
    "latin-1 byte": ({".xyz": ("".join(f"{x}\n" for x in XYZ[:3]) + "1 2 3\xe9\n").encode("latin-1")},
                     "{root}/s100k.xyz:4: byte 0xe9 is not UTF-8 text (expected ASCII)"),
    "xyz is a directory": ({".xyz": "dir"}, "{root}/s100k.xyz: is a directory (expected a file)"),
    "missing normals": ({".normals": None},
                        "train.txt:1: names shape 's100k' but {root}/s100k.normals is missing"),
    "normals count mismatch": ({".normals": NORMALS[:-3]},
                               "{root}/s100k.normals: 17 normals for 20 points in s100k.xyz"),
    "zero normal": ({".normals": _set(6, "0 0 0")(NORMALS)},
                    "{root}/s100k.normals:7: zero-length normal (1 such rows)"),
    "non-unit normal": ({".normals": _set(1, "0 0 2")(NORMALS)},
                        "{root}/s100k.normals:2: normal length 2 is not unit (tolerance 0.001; 1 such rows)"),
    "pidx out of range": ({".pidx": _set(3, "20")(PIDX)}, "{root}/s100k.pidx:4: index 20 is out of range [0, 20)"),
    "pidx beyond int64": ({".pidx": _set(0, str(10 ** 30))(PIDX)},
                          f"{{root}}/s100k.pidx:1: index {10 ** 30} is out of range [0, 20)"),
    "pidx duplicate": ({".pidx": _set(4, PIDX[1])(PIDX)}, f"{{root}}/s100k.pidx:5: index {PIDX[1]} repeats line 2"),
    "pidx non-integer": ({".pidx": _set(2, "2.5")(PIDX)}, "{root}/s100k.pidx:3: not an integer index: '2.5'"),
    "pidx utf-16": ({".pidx": "".join(f"{x}\n" for x in PIDX).encode("utf-16")},
                    "{root}/s100k.pidx: UTF-16 text (expected ASCII)"),
    "list names a missing shape": ({"train.txt": [SHAPE, "gone100k"]},
                                   "train.txt:2: names shape 'gone100k' but {root}/gone100k.xyz is missing"),
}


@pytest.mark.parametrize("case", sorted(SOURCE_CASES))
def test_a_malformed_pcpnet_file_fails_its_unit_with_one_line(tmp_path, capsys, case):
    files, message = SOURCE_CASES[case]
    root = tmp_path / "data"
    _write_set(root, files)
    code, err, _ = _run(tmp_path, capsys, "source", "--keep-going")
    shape = "gone100k" if "gone100k" in message else SHAPE
    assert err == [f"failed source:bad/{shape}: " + message.format(root=root)]
    assert code == 1
    # the good shape of the 'missing shape' case completes; the failing unit never does
    assert len(_complete(tmp_path, "source")) == (1 if shape != SHAPE else 0)


# list files are read while the dataset resolves: a bad one stops the command before any unit (setup, exit 2)
LIST_CASES = {
    "bad name": ({"train.txt": [SHAPE, "a b"]}, "{root}/train.txt:2: 'a b' is not a shape name"),
    "path as name": ({"train.txt": ["../s100k"]}, "{root}/train.txt:1: '../s100k' is not a shape name"),
    "utf-16 list": ({"train.txt": f"{SHAPE}\n".encode("utf-16")}, "{root}/train.txt: UTF-16 text (expected ASCII)"),
    "list is a directory": ({"test.txt": "dir"}, "{root}/test.txt: is a directory (expected a list file)"),
}


@pytest.mark.parametrize("case", sorted(LIST_CASES))
def test_a_malformed_list_file_stops_the_command_with_one_line(tmp_path, capsys, case):
    files, message = LIST_CASES[case]
    root = tmp_path / "data"
    _write_set(root, files)
    code, err, _ = _run(tmp_path, capsys, "source")
    assert err == ["normals: error: " + message.format(root=root)] and code == 2
    assert _complete(tmp_path, "source") == []


def _degenerate(kind: str) -> list[str]:
    if kind == "identical":
        return ["0.5 0.25 1"] * N
    if kind == "collinear":
        t = np.linspace(-1, 1, N)
        return _lines(np.stack([t, 2 * t, -3 * t], axis=1))
    # half the cloud at one position: their 8 nearest neighbours all coincide
    return _lines(np.concatenate([np.full((N // 2, 3), 0.1), np.random.default_rng(1).normal(size=(N // 2, 3))]))


@pytest.mark.parametrize("kind, message", [
    ("identical", "s100k: all 20 points are identical: no patch has a plane, so no frame is defined"),
    ("collinear", "s100k: all 20 points lie on one line: no patch has a plane, so no frame is defined"),
    # the queries of a test shape are its pidx points; those in the first half all share one position
    ("duplicates", r"s100k: the 8 nearest neighbours of point \d+ all sit at its position \(duplicate points; "
                   rf"{np.count_nonzero(GOOD_PIDX < N // 2)} such queries\): its patch has no radius"),
])
def test_a_degenerate_cloud_fails_pca_frames_with_one_line(tmp_path, capsys, kind, message):
    _write_set(tmp_path / "data", {".xyz": _degenerate(kind)})
    # no training shapes: the trainer then asks nothing of pca_frames, whose patches take all 8 cached neighbours
    code, err, _ = _run(tmp_path, capsys, "pca_frames", "-p", "knn.k=8", train_lists="[]")
    assert len(err) == 1 and re.fullmatch("failed pca_frames:bad/s100k: " + message, err[0]), err
    assert code == 1
    assert len(_complete(tmp_path, "knn")) == 1 and _complete(tmp_path, "pca_frames") == []


def _ply(body: bytes | str, vertices: int = N, fmt: str = "binary_little_endian", extra_header: str = "",
         props: str = "property float x\nproperty float y\nproperty float z\n") -> bytes:
    header = f"ply\nformat {fmt} 1.0\nelement vertex {vertices}\n{props}{extra_header}end_header\n"
    return header.encode() + (body.encode() if isinstance(body, str) else body)


def _pcd(body: bytes | str, mode: str = "binary", fields: str = "x y z", points: int = N) -> bytes:
    header = (f"VERSION .7\nFIELDS {fields}\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {points}\nHEIGHT 1\n"
              f"POINTS {points}\nDATA {mode}\n")
    return header.encode() + (body.encode() if isinstance(body, str) else body)


F32 = POINTS.astype("<f4").tobytes()
ROWS = "".join(f"{line}\n" for line in _lines(POINTS))
F64_BIG = POINTS.copy()
F64_BIG[3, 1] = 2e200

# case -> (file name, its bytes, the message after "normals: error: " with {dir} the folder)
CLOUD_CASES = {
    "empty": ("c.xyz", b"", "{dir}/c.xyz: empty file"),
    "cloud is a directory": ("c.xyz", None, "{dir}/c.xyz: is a directory (expected a point cloud file)"),
    "xyz beyond float32": ("c.xyz", ROWS.replace(_lines(POINTS)[4], "1 2e200 3").encode(),
                           "{dir}/c.xyz:5: column 2 value 2e200 is beyond float32 range"),
    "xyz utf-16": ("c.xyz", ROWS.encode("utf-16"), "{dir}/c.xyz: UTF-16 text (expected ASCII)"),
    "truncated binary ply": ("c.ply", _ply(F32[:-20]),
                             "{dir}/c.ply: PLY header announces 20 vertices, the binary_little_endian body holds 18 "
                             "and 4 bytes more (12 bytes each)"),
    "binary ply with more vertices": ("c.ply", _ply(F32, vertices=15),
                                      "{dir}/c.ply: PLY header announces 15 vertices, the binary_little_endian body "
                                      "holds 20 (12 bytes each)"),
    "truncated faces": ("c.ply", _ply(F32 + b"\x03" + np.arange(3, dtype="<i4").tobytes(),
                                      extra_header="element face 2\nproperty list uchar int vertex_indices\n"),
                        "{dir}/c.ply: PLY body ends inside element 'face' (header announces element vertex 20, "
                        "element face 2)"),
    "ascii ply with fewer rows": ("c.ply", _ply("".join(f"{x}\n" for x in _lines(POINTS)[:17]), fmt="ascii"),
                                  "{dir}/c.ply: PLY header announces 20 vertices, the ascii body holds 17 rows"),
    "ascii ply short row": ("c.ply", _ply(ROWS.replace(_lines(POINTS)[2], "1 2"), fmt="ascii"),
                            "{dir}/c.ply:10: expected 3 columns, found 2"),
    "ply without vertex element": ("c.ply", b"ply\nformat ascii 1.0\nelement face 0\n"
                                            b"property list uchar int vertex_indices\nend_header\n",
                                   "{dir}/c.ply: PLY header has no vertex element, only element face 0"),
    "ply vertex without z": ("c.ply", _ply(F32[:N * 8], props="property float x\nproperty float y\n"),
                             "{dir}/c.ply: PLY vertex properties ['x', 'y'] have no x y z"),
    "ply double beyond float32": ("c.ply", _ply(F64_BIG.astype("<f8").tobytes(),
                                                props="property double x\nproperty double y\nproperty double z\n"),
                                  f"{{dir}}/c.ply: point 3 is beyond float32 range: {F64_BIG[3].tolist()}"),
    "ply without end_header": ("c.ply", b"ply\nformat ascii 1.0\nelement vertex 3\n",
                               "{dir}/c.ply: PLY header has no end_header line"),
    "truncated binary pcd": ("c.pcd", _pcd(F32[:-12]),
                             "{dir}/c.pcd: PCD header announces 20 points, the binary data holds 19 (12 bytes each)"),
    "ascii pcd with fewer rows": ("c.pcd", _pcd("".join(f"{x}\n" for x in _lines(POINTS)[:-1]), mode="ascii"),
                                  "{dir}/c.pcd: PCD header announces 20 points, the ascii data holds 19 rows"),
    "pcd without x y z": ("c.pcd", _pcd(F32, fields="a b c"), "{dir}/c.pcd: PCD fields ['a', 'b', 'c'] have no x y z"),
    "pcd unsupported data mode": ("c.pcd", _pcd(F32, mode="binary_compressed"),
                                  "{dir}/c.pcd: PCD DATA binary_compressed is not supported (use ascii or binary)"),
    "truncated off": ("c.off", ("OFF\n20 0 0\n" + "".join(f"{x}\n" for x in _lines(POINTS)[:12])).encode(),
                      "{dir}/c.off: OFF header announces 20 vertices and 0 faces (20 rows), the body holds 12 rows"),
    "truncated binary stl": ("c.stl", bytes(80) + np.uint32(4).tobytes() + bytes(120),
                             "{dir}/c.stl: STL header announces 4 triangles, the binary body holds 2 and 20 bytes more "
                             "(50 bytes each)"),
    "broken obj": ("c.obj", b"v 1 2\nv a b c\n", None),
    "identical points": ("c.xyz", ("0.5 0.25 1\n" * N).encode(),
                         "{dir}/c.xyz: all 20 points are identical: no plane fits it, so normals are undefined"),
    "collinear points": ("c.xyz", "".join(f"{x}\n" for x in _degenerate("collinear")).encode(),
                         "{dir}/c.xyz: all 20 points lie on one line: no plane fits it, so normals are undefined"),
}


@pytest.mark.parametrize("case", sorted(CLOUD_CASES))
def test_a_malformed_cloud_fails_estimate_with_one_line(tmp_path, capsys, case):
    name, data, message = CLOUD_CASES[case]
    path = tmp_path / name
    if data is None:
        path.mkdir()
    else:
        path.write_bytes(data)
    out = tmp_path / "out.ply"
    code = main(["estimate", str(path), "--k", "8", "--out", str(out)])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and code == 1 and not out.exists(), (code, err)
    if message is None:  # trimesh's own wording: one line naming the file is all we promise
        assert err[0].startswith(f"normals: error: {path}: cannot be read as a point cloud or mesh (")
    else:
        assert err[0] == "normals: error: " + message.format(dir=tmp_path)


def test_the_good_files_of_each_format_are_read(tmp_path, capsys):
    """The checks refuse only what is wrong: the same 20 points written correctly in every format estimate."""
    files = {"g.ply": _ply(F32), "ga.ply": _ply(ROWS, fmt="ascii"), "g.pcd": _pcd(F32),
             "ga.pcd": _pcd(ROWS, mode="ascii"), "g.xyz": codecs.BOM_UTF8 + ROWS.encode(),
             "g.off": ("OFF\n20 0 0\n" + ROWS).encode(),
             "gf.ply": _ply(F32 + (b"\x03" + np.arange(3, dtype="<i4").tobytes()) * 2,
                            extra_header="element face 2\nproperty list uchar int vertex_indices\n")}
    from stages.formats.cloud_io import read_cloud

    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
        np.testing.assert_allclose(read_cloud(tmp_path / name), POINTS, atol=1e-6, err_msg=name)
    assert main(["estimate", str(tmp_path / "g.ply"), "--k", "8", "--out", str(tmp_path / "o.xyz")]) == 0
    assert np.loadtxt(tmp_path / "o.normals").shape == (N, 3)


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EFBIG])
def test_a_full_disk_or_file_size_limit_is_one_line_and_exit_3(tmp_path, capsys, monkeypatch, code):
    def refuse(tmp, *args, **kwargs):
        raise OSError(code, os.strerror(code), str(tmp))

    monkeypatch.setattr(pipeline.store, "_write_verified", refuse)
    _write_set(tmp_path / "data", {})
    exit_code, err, _ = _run(tmp_path, capsys, "source")
    # the store writer's wording is its own; the line names the cache folder and the OS's reason
    assert len(err) == 1 and err[0].startswith(f"failed source:bad/s100k: {tmp_path}/cache/stores/source")
    assert os.strerror(code) in err[0]
    assert exit_code == 3 and _complete(tmp_path, "source") == []
    assert not list((tmp_path / "cache" / "stores" / "source").glob("*.tmp-*"))  # the half-written store is gone


def test_an_os_refusal_outside_a_unit_is_one_line_and_exit_3(tmp_path, capsys, monkeypatch):
    def refuse(path, points, normals, protect=()):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(stages.commands.estimate, "write_normals", refuse)
    (tmp_path / "c.xyz").write_text(ROWS)
    assert main(["estimate", str(tmp_path / "c.xyz"), "--k", "8", "--out", str(tmp_path / "o.ply")]) == 3
    assert capsys.readouterr().err == f"normals: error: {tmp_path}/o.ply: No space left on device\n"


def _boom(*args, **kwargs):
    raise RuntimeError("boom\nsecond line")


@pytest.mark.parametrize("debug", ["", "--debug", "NORMALS_DEBUG"])
def test_an_internal_error_is_one_line_exit_4_and_its_traceback_goes_to_the_log(tmp_path, capsys, monkeypatch,
                                                                                debug):
    monkeypatch.setattr(stages.dag.source, "shape_attrs", _boom)
    if debug == "NORMALS_DEBUG":
        monkeypatch.setenv("NORMALS_DEBUG", "1")
    else:
        monkeypatch.delenv("NORMALS_DEBUG", raising=False)
    _write_set(tmp_path / "data", {})
    code, err, _ = _run(tmp_path, capsys, "source", *([debug] if debug == "--debug" else []))
    log = tmp_path / "cache" / "logs" / "errors.log"
    assert code == 4 and _complete(tmp_path, "source") == []
    assert err[0] == (f"failed source:bad/s100k: internal error RuntimeError: boom (traceback in {log}; "
                      f"--debug prints it)")
    if debug:
        assert err[1] == "Traceback (most recent call last):" and err[-2:] == ["RuntimeError: boom", "second line"]
        assert any("in _boom" in line for line in err)
    else:
        assert len(err) == 1
    logged = log.read_text()
    assert logged.startswith("== ") and " source:bad/s100k (key " in logged and "RuntimeError: boom" in logged


def test_an_internal_error_outside_a_unit_creates_no_cache(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(stages.commands.estimate, "read_cloud", _boom)
    monkeypatch.chdir(tmp_path)
    assert main(["estimate", "c.xyz"]) == 4
    err = capsys.readouterr().err
    assert err == "normals: error: internal error RuntimeError: boom (--debug prints the traceback)\n"
    assert not (tmp_path / ".normals-cache").exists()
    assert main(["estimate", "c.xyz", "--debug"]) == 4
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("normals: error: internal error RuntimeError") and err[1].startswith("Traceback")


def test_a_run_exits_with_its_worst_failure_class(tmp_path, capsys, monkeypatch):
    """One shape's input is malformed (1), another's compute hits a bug (4): --keep-going reports both, exits 4."""
    original = stages.dag.source.shape_attrs
    monkeypatch.setattr(stages.dag.source, "shape_attrs",
                        lambda name, points: _boom() if name == "b100k" else original(name, points))
    root = tmp_path / "data"
    _write_set(root, {".xyz": _set(0, "1 2")(XYZ)}, train=[SHAPE, "b100k"])
    for suffix in (".xyz", ".normals", ".pidx"):
        (root / f"b100k{suffix}").write_bytes((root / f"{SHAPE}{suffix}").read_bytes() if suffix != ".xyz" else
                                              "".join(f"{x}\n" for x in XYZ).encode())
    code, err, out = _run(tmp_path, capsys, "source", "--keep-going")
    assert code == 4 and len(err) == 2 and "2 units: 2 failed in " in out
    assert {line.split(": ", 1)[0] for line in err} == {"failed source:bad/s100k", "failed source:bad/b100k"}


def test_a_broken_pipe_exits_0_silently(tmp_path, capsys, monkeypatch):
    def closed(*args, **kwargs):
        raise BrokenPipeError(errno.EPIPE, "Broken pipe")

    monkeypatch.setattr(stages.commands.estimate, "read_cloud", closed)
    assert main(["estimate", str(tmp_path / "c.xyz")]) == 0
    assert capsys.readouterr().err == ""


def test_debug_is_accepted_everywhere_and_help_lists_the_exit_codes(capsys):
    parser = build_parser("normals")
    for argv in (["--debug", "plan"], ["plan", "--debug"], ["run", "--debug"], ["verify", "--debug"]):
        assert parser.parse_args(argv).debug is True
    assert parser.parse_args(["plan"]).debug is False
    assert main(["estimate", "x.xyz", "--debug", "--k", "0", "--bogus"]) == 2
    assert capsys.readouterr().err == "normals: error: unrecognized arguments: --bogus\n"
    text = parser.format_help()
    for code, kind in ((0, "ok"), (1, "input"), (2, "setup"), (3, "environment"), (4, "internal"),
                       (130, "interrupted")):
        assert re.search(rf"^  {code} +{kind} ", text, re.M), kind


def test_a_truncated_mesh_of_a_mesh_dataset_fails_source_with_one_line(tmp_path, capsys):
    """The generator's meshes get the same header-against-body check before trimesh reads them."""
    root = tmp_path / "meshes"
    root.mkdir()
    (root / "m.ply").write_bytes(_ply(F32[:-20]))
    manifest = tmp_path / "m.yaml"
    manifest.write_text(f"datasets:\n  meshes:\n    kind: mesh_dir\n    root: {root}\n    points: 100\n    pidx: 10\n")
    code = main(["run", "--manifest", str(manifest), "--dataset", "meshes", "--only", "source",
                 "--cache", str(tmp_path / "cache"), "--scheduler", "sync"])
    err = capsys.readouterr().err.splitlines()
    assert code == 1 and len(err) == 1, err
    assert re.fullmatch(rf"failed source:meshes/m100\S*: {root}/m\.ply: PLY header announces 20 vertices, the "
                        r"binary_little_endian body holds 18 and 4 bytes more \(12 bytes each\)", err[0]), err
    assert _complete(tmp_path, "source") == []
