"""The refusals and outputs of issue 27 through the real CLI: each case's exit code, its one stderr line, and nothing
left behind (no output file, no temporary, no datasets-file entry, no complete store).

Outputs are whole or absent and never overwrite the input; option and ``-p`` values are refused at plan time in
their class; files that are not regular are refused before they are opened; add-meshes and import-normals report
each failing file once and record nothing."""
import errno
import os
import re
import signal
from pathlib import Path

import numpy as np
import pytest

import pipeline.files
from stages.app import main
from stages.formats.cloud_io import read_cloud

N = 60


def _err(capsys) -> list[str]:
    return [line for line in capsys.readouterr().err.splitlines() if line.strip()]


@pytest.fixture
def cloud(tmp_path) -> Path:
    path = tmp_path / "c.xyz"
    np.savetxt(path, np.random.default_rng(0).normal(size=(N, 3)), fmt="%.6f")
    return path


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name)


# --- estimate: options, outputs ----------------------------------------------------------------------------------

@pytest.mark.parametrize("flags, message", [
    (["--k", "2"], "--k 2: --method pca needs k >= 3"),
    (["--k", "0"], "--k 0: --method pca needs k >= 3"),
    (["--degree", "0"], "--degree 0: must be in [1, 4]"),
    (["--method", "jet", "--degree", "5"], "--degree 5: must be in [1, 4]"),
    (["--method", "jet", "--k", "5"], "--k 5: --method jet at --degree 2 needs k >= 6"),
])
def test_an_impossible_k_or_degree_is_a_usage_error(cloud, capsys, flags, message):
    out = cloud.with_name("o.xyz")
    assert main(["estimate", str(cloud), *flags, "--out", str(out)]) == 2
    assert _err(capsys) == [f"normals: error: {message}"] and not out.exists()


def test_a_k_beyond_the_cloud_is_the_cloud_s_fault(cloud, capsys):
    assert main(["estimate", str(cloud), "--k", str(N + 1), "--out", str(cloud.with_name("o.ply"))]) == 1
    assert _err(capsys) == [f"normals: error: {cloud}: k must be in [3, N={N}] for pca; got {N + 1}"]


@pytest.mark.parametrize("given, out", [("c.xyz", "c.xyz"), ("link.xyz", "c.xyz"), ("c.xyz", "link.xyz"),
                                        ("c.normals", "c.xyz")])
def test_the_output_never_overwrites_the_input(cloud, capsys, given, out):
    """The same file by its name, through a link, or as the .normals an .xyz output writes beside it."""
    cloud.with_name("link.xyz").symlink_to(cloud)
    cloud.with_suffix(".normals").write_text("0 0 1\n" * N)
    source = cloud.with_name(given)
    if given.endswith(".normals"):  # a .normals input read as a 3-column cloud
        source = cloud.with_name("n.xyz")
        source.symlink_to(cloud.with_suffix(".normals"))
    before = {p.name: p.read_bytes() for p in cloud.parent.iterdir()}
    code = main(["estimate", str(source), "--k", "8", "--out", str(cloud.with_name(out))])
    err = _err(capsys)
    assert code == 2 and len(err) == 1 and re.fullmatch(r"normals: error: --out \S+: is the input file \S+; give "
                                                         r"another output name", err[0]), err
    assert {p.name: p.read_bytes() for p in cloud.parent.iterdir()} == before


@pytest.mark.parametrize("scale, offset", [(1e-7, 0.0), (1.0, 1e6), (1.0, 0.0)])
@pytest.mark.parametrize("suffix", [".xyz", ".ply"])
def test_the_output_holds_every_point_exactly(tmp_path, capsys, scale, offset, suffix):
    """Micrometre clouds and clouds offset by 1e6 (which %.6f text would round to 0.000000, and float32 would move
    by 0.03) read back as the input's floats, in text (shortest round-trip form) and in PLY (float64 where float32
    would move one)."""
    points = np.random.default_rng(1).normal(size=(N, 3)) * scale + offset
    source = tmp_path / "s.xyz"
    source.write_text("".join(" ".join(repr(float(v)) for v in row) + "\n" for row in points))
    out = tmp_path / f"o{suffix}"
    assert main(["estimate", str(source), "--k", "8", "--out", str(out)]) == 0
    assert (read_cloud(out) == points).all()
    if suffix == ".xyz":
        normals = np.loadtxt(out.with_suffix(".normals"))
        assert normals.shape == (N, 3) and np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-6)


def test_a_float32_cloud_stays_a_float32_ply(tmp_path, capsys):
    points = np.random.default_rng(2).normal(size=(N, 3)).astype(np.float32)
    source = tmp_path / "s.xyz"
    source.write_text("".join(" ".join(repr(float(v)) for v in row) + "\n" for row in points))
    assert main(["estimate", str(source), "--k", "8", "--out", str(tmp_path / "o.ply")]) == 0
    assert b"property float x\n" in (tmp_path / "o.ply").read_bytes()[:400]
    assert (read_cloud(tmp_path / "o.ply") == points).all()


@pytest.mark.parametrize("fail_on", [0, 1])
def test_a_full_disk_leaves_neither_file_of_a_pair(cloud, capsys, monkeypatch, fail_on):
    """The .xyz written, then the disk fills on the .normals (or on the .xyz): no target exists, no temporary."""
    writes = []

    def refusing_open(path, *args, **kwargs):
        if ".tmp-" not in str(path):  # the cloud's read
            return open(path, *args, **kwargs)
        writes.append(path)
        if len(writes) - 1 == fail_on:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return open(path, *args, **kwargs)

    monkeypatch.setattr(pipeline.files, "open", refusing_open, raising=False)
    out = cloud.with_name("o.xyz")
    assert main(["estimate", str(cloud), "--k", "8", "--out", str(out)]) == 3
    target = out if fail_on == 0 else out.with_suffix(".normals")
    assert _err(capsys) == [f"normals: error: {target}: No space left on device"]
    assert not out.exists() and not out.with_suffix(".normals").exists() and _leftovers(cloud.parent) == []


def test_an_interrupt_while_writing_leaves_the_old_files(cloud, capsys, monkeypatch):
    """Ctrl-C in the middle of the .normals write: the earlier o.xyz / o.normals stay as they were, whole."""
    out = cloud.with_name("o.xyz")
    out.write_text("old\n")
    out.with_suffix(".normals").write_text("old normals\n")
    from stages.formats import cloud_io

    calls = []
    original = cloud_io.text_rows

    def interrupted(values):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return original(values)

    monkeypatch.setattr(cloud_io, "text_rows", interrupted)
    assert main(["estimate", str(cloud), "--k", "8", "--out", str(out)]) == 130
    assert out.read_text() == "old\n" and out.with_suffix(".normals").read_text() == "old normals\n"
    assert _leftovers(cloud.parent) == []


def test_signals_wait_while_a_pair_is_renamed(tmp_path):
    """A SIGINT sent during the renames is delivered after both: the pair is never renamed in part."""
    seen = []
    previous = signal.signal(signal.SIGINT, lambda *a: seen.append(sorted(p.name for p in tmp_path.iterdir())))
    real_replace = os.replace

    def replace_then_signal(src, dst):
        real_replace(src, dst)
        if not seen and Path(dst).name == "a.xyz":
            os.kill(os.getpid(), signal.SIGINT)

    try:
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(pipeline.files.os, "replace", replace_then_signal)
            pipeline.files.write_whole({tmp_path / "a.xyz": lambda fh: fh.write(b"a"),
                                        tmp_path / "a.normals": lambda fh: fh.write(b"b")})
    finally:
        signal.signal(signal.SIGINT, previous)
    assert seen == [["a.normals", "a.xyz"]]


# --- planeless neighbourhoods --------------------------------------------------------------------------------------

def _crossing_lines(path: Path) -> None:
    t = np.linspace(-1, 1, 100)
    zero = np.zeros_like(t)
    np.savetxt(path, np.concatenate([np.stack([t, zero, zero], 1), np.stack([zero, t, zero], 1)]), fmt="%.6f")


def _copies(path: Path) -> None:
    points = np.random.default_rng(3).normal(size=(200, 3))
    points[:40] = points[7]
    np.savetxt(path, points, fmt="%.6f")


@pytest.mark.parametrize("make, count, total", [(_crossing_lines, None, 200), (_copies, 40, 200)])
def test_a_neighbourhood_without_a_plane_is_flagged_or_refused(tmp_path, capsys, make, count, total):
    source = tmp_path / "s.xyz"
    make(source)
    out = tmp_path / "o.ply"
    assert main(["estimate", str(source), "--k", "8", "--out", str(out)]) == 0
    err = _err(capsys)
    pattern = (rf"normals: warning: {re.escape(str(source))}: (\d+) of {total} points \(the first: point \d+\) "
               r"have 8 nearest neighbours that coincide or lie on one line: no plane fits them, so their "
               r"normals are arbitrary \(written anyway; --strict refuses\)")
    match = re.fullmatch(pattern, err[0]) if len(err) == 1 else None
    assert match, err
    flagged = int(match.group(1))
    # the crossing lines: every point but those near the crossing, whose 8 neighbours span both lines; the copies:
    # the 40 and the few points whose 8 neighbours are those copies and themselves (two places: a line)
    assert count <= flagged <= count + 8 if count is not None else total - 20 <= flagged < total
    out.unlink()
    assert main(["estimate", str(source), "--k", "8", "--out", str(out), "--strict"]) == 1
    err = _err(capsys)
    assert len(err) == 1 and err[0].startswith(f"normals: error: {source}: {flagged} of {total} points")
    assert not out.exists()


def test_a_cloud_with_planes_everywhere_gives_no_warning(cloud, capsys):
    assert main(["estimate", str(cloud), "--k", "8", "--out", str(cloud.with_name("o.ply")), "--strict"]) == 0
    assert _err(capsys) == []


# --- the cache, manifests and -p -----------------------------------------------------------------------------------

MESH = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


@pytest.fixture
def meshes(tmp_path) -> Path:
    """A datasets file of a one-mesh test-only dataset ``m`` (planning it is quick: nothing computes)."""
    folder = tmp_path / "meshes"
    folder.mkdir()
    (folder / "tet.obj").write_text(MESH)
    manifest = tmp_path / "m.yaml"
    manifest.write_text(f"datasets:\n  m:\n    kind: mesh_dir\n    root: {folder}\n    points: 200\n    pidx: 20\n")
    return manifest


def _plan(tmp_path, meshes, *flags) -> int:
    return main(["plan", "--manifest", str(meshes), "--dataset", "m", "--cache", str(tmp_path / "cache"), *flags])


@pytest.mark.parametrize("command", ["plan", "run", "status", "verify"])
def test_a_cache_path_that_is_a_file_is_one_line(tmp_path, capsys, command):
    cache = tmp_path / "cachefile"
    cache.write_text("not a folder")
    assert main([command, "--cache", str(cache)]) == 2
    assert _err(capsys) == [f"normals: error: {cache}: is a file, not a cache folder (--cache or $NORMALS_CACHE)"]
    assert cache.read_text() == "not a folder"


@pytest.mark.parametrize("override, message", [
    ("train.seed=99999999999999999999999",
     "-p train.seed=99999999999999999999999: train.seed must be <= 9223372036854775807; got 99999999999999999999999"),
    ("queries.seed=-1", "-p queries.seed=-1: queries.seed must be >= 0; got -1"),
    ("knn.k=true", "-p knn.k=True: knn.k must be an int; got True"),
    ("knn.k=8.0", "-p knn.k=8.0: knn.k must be an int; got 8.0"),
    ("knn.k='8'", "-p knn.k='8': knn.k must be an int; got '8'"),
    ("orient.sources=[pca:k=abc]",
     "orient.sources: row selector 'pca:k=abc': no pca row has k=abc (the rows: pca:k=18, pca:k=112, pca:k=450)"),
    ("orient.sources=[pcaa]", "orient.sources: row selector 'pcaa': no row is of family 'pcaa' (did you mean 'pca'?)"),
    ("orient.sources=[pca:kk=112]", "orient.sources: row selector 'pca:kk=112': pca rows have no parameter 'kk' "
                                    "(they have k)"),
    ("orient.sources=[pca:k=5]",
     "orient.sources: row selector 'pca:k=5': no pca row has k=5 (the rows: pca:k=18, pca:k=112, pca:k=450)"),
    ("orient.sources=[network:k=3]", "orient.sources: row selector 'network:k=3': network rows have no parameter 'k' "
                                     "(they have none)"),
])
def test_a_bad_p_value_is_refused_at_plan_time(tmp_path, meshes, capsys, override, message):
    assert _plan(tmp_path, meshes, "-p", override) == 2
    assert _err(capsys) == [f"normals: error: {message}"]
    assert not (tmp_path / "cache" / "stores").exists()


def test_selectors_of_rows_that_exist_are_accepted(tmp_path, meshes, capsys):
    for sources in ("[pca:k=18, jet:k=112, network, imported]", "[jet:degree=2]"):
        assert _plan(tmp_path, meshes, "-p", f"orient.sources={sources}") == 0
    # a k the baselines are given
    assert _plan(tmp_path, meshes, "-p", "baseline.pca_k=[24]", "-p", "orient.sources=[pca:k=24]") == 0
    # the default selectors may select nothing (other baselines, as asked); the same selector given is refused
    assert _plan(tmp_path, meshes, "-p", "baseline.pca_k=[24]") == 0
    capsys.readouterr()
    assert _plan(tmp_path, meshes, "-p", "baseline.pca_k=[24]", "-p", "orient.sources=[pca:k=112]") == 2
    assert _err(capsys) == ["normals: error: orient.sources: row selector 'pca:k=112': no pca row has k=112 (the "
                            "rows: pca:k=24)"]


@pytest.mark.parametrize("body, message", [
    ("datasets: {}\n".encode("utf-16"), "{path}: UTF-16 text (expected UTF-8)"),
    (b"datasets: {}\n# caf\xe9\n", "{path}:2: byte 0xe9 is not UTF-8 text"),
    (None, "{path}: is a FIFO (named pipe) (expected a YAML datasets file)"),
])
def test_a_datasets_file_that_is_not_utf8_text_is_one_line(tmp_path, capsys, body, message):
    path = tmp_path / "d.yaml"
    if body is None:
        os.mkfifo(path)
    else:
        path.write_bytes(body)
    assert main(["plan", "--manifest", str(path), "--cache", str(tmp_path / "cache")]) == 2
    assert _err(capsys) == ["normals: error: " + message.format(path=path)]


def test_a_bad_params_value_in_a_datasets_file_names_the_file(tmp_path, meshes, capsys):
    meshes.write_text(meshes.read_text() + "    params: {knn: {k: eight}}\n")
    assert _plan(tmp_path, meshes) == 2
    assert _err(capsys) == ["normals: error: m.yaml:2: dataset 'm' params: knn.k must be an int; got 'eight'"]
    meshes.write_text(meshes.read_text().replace("{knn: {k: eight}}", "{knn: {kk: 8}}"))
    assert _plan(tmp_path, meshes) == 2
    assert _err(capsys) == ["normals: error: m.yaml:2: dataset 'm' params: knn.kk is no parameter of stage 'knn' "
                            "(it has block, k)"]


# --- meshes that cannot be sampled ---------------------------------------------------------------------------------

@pytest.mark.parametrize("mesh, problem", [
    ("v 0 0\nv 1 0\nv 0 1\nf 1 2 3\n", "has vertices of 2 coordinates (expected 3)"),
    ("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 3 2\n",
     "has no triangle of positive area (2 triangles, all degenerate): there is no surface to sample"),
])
def test_a_mesh_that_cannot_be_sampled_fails_source_naming_the_file(tmp_path, capsys, mesh, problem):
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / "b.obj").write_text(mesh)
    manifest = tmp_path / "m.yaml"
    manifest.write_text(f"datasets:\n  m:\n    kind: mesh_dir\n    root: {folder}\n    points: 100\n    pidx: 10\n")
    code = main(["run", "--manifest", str(manifest), "--dataset", "m", "--only", "source", "--cache",
                 str(tmp_path / "cache"), "--scheduler", "sync", "--quiet"])
    err = _err(capsys)
    assert code == 1 and len(err) == 1 and err[0].endswith(f": mesh file '{folder / 'b.obj'}' {problem}"), err
    assert err[0].startswith("failed source:m/b100")
    assert not list((tmp_path / "cache" / "stores" / "source").glob("*/_complete.json"))


# --- add-meshes and import-normals ---------------------------------------------------------------------------------

def test_add_meshes_reports_a_bad_mesh_once_and_records_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "good.obj").write_text(MESH)
    (folder / "flat.obj").write_text("v 0 0\nv 1 0\nv 0 1\nf 1 2 3\n")
    to = tmp_path / "datasets.yaml"
    to.write_text("datasets: {}\n")
    code = main(["add-meshes", str(folder), "--name", "m01", "--points", "100", "--to", str(to), "--cache",
                 str(tmp_path / "cache"), "--scheduler", "sync"])
    captured = capsys.readouterr()
    err = [line for line in captured.err.splitlines() if line.strip()]
    assert code == 1 and captured.out == "", captured.out
    assert len(err) == 1 and f"mesh file '{folder / 'flat.obj'}' has vertices of 2 coordinates" in err[0], err
    assert err[0].endswith("(and 5 more units alike)")
    assert to.read_text() == "datasets: {}\n" and _leftovers(tmp_path) == []


def test_import_normals_names_the_line_and_records_nothing(tmp_path, meshes, capsys):
    cache = ["--cache", str(tmp_path / "cache")]
    assert main(["run", "--manifest", str(meshes), "--dataset", "m", "--only", "source", *cache, "--quiet",
                 "--scheduler", "sync"]) == 0
    to = tmp_path / "datasets.yaml"
    preds = tmp_path / "preds"
    preds.mkdir()
    from stages.app import workspace

    ws = workspace(tmp_path / "cache", [meshes])
    tests = [s for s in ws.view("m").members if ws.view("m").in_group(s, "test")]
    for i, shape in enumerate(tests):
        rows = ["0 0 1"] * 20  # the .pidx points' rows: all of them are read
        if i == 0:
            rows[3] = "0 0 0"  # line 5: a blank line comes first
        (preds / f"{shape}.normals").write_text("\n" + "\n".join(rows) + "\n")
    code = main(["import-normals", str(preds), "--method", "Other", "--manifest", str(meshes), "--dataset", "m",
                 "--to", str(to), *cache, "--scheduler", "sync"])
    captured = capsys.readouterr()
    err = [line for line in captured.err.splitlines() if line.strip()]
    assert code == 1 and captured.out == "" and not to.exists()
    assert len(err) == 1 and err[0].endswith(f"{preds / tests[0]}.normals:5: zero-length normal (1 such rows read)")


# --- files that are not regular ------------------------------------------------------------------------------------

def _pcpnet(tmp_path: Path, test_list) -> Path:
    root = tmp_path / "data"
    root.mkdir()
    points = np.random.default_rng(0).normal(size=(30, 3))
    np.savetxt(root / "s100k.xyz", points, fmt="%.6f")
    np.savetxt(root / "s100k.normals", points / np.linalg.norm(points, axis=1, keepdims=True), fmt="%.6f")
    (root / "s100k.pidx").write_text("0\n1\n2\n")
    test_list(root / "test.txt")
    manifest = tmp_path / "p.yaml"
    manifest.write_text(f"datasets:\n  p:\n    kind: pcpnet_dir\n    root: {root}\n    train: []\n"
                        f"    test: {{None: test.txt}}\n")
    return manifest


@pytest.mark.parametrize("make, message", [
    (os.mkfifo, "{path}: is a FIFO (named pipe) (expected a list file)"),
    (lambda path: path.symlink_to("/dev/zero"), "{path}: is a character device (expected a list file)"),
    (lambda path: path.write_text(""), "{path}: names no shapes (an empty list file)"),
    (lambda path: path.write_text("\n\n"), "{path}: names no shapes (an empty list file)"),
])
def test_a_list_that_is_not_a_regular_file_or_empty_is_refused_at_once(tmp_path, capsys, make, message):
    manifest = _pcpnet(tmp_path, make)
    assert main(["plan", "--manifest", str(manifest), "--dataset", "p", "--cache", str(tmp_path / "cache")]) == 2
    assert _err(capsys) == ["normals: error: " + message.format(path=tmp_path / "data" / "test.txt")]


def test_a_list_beyond_its_size_bound_is_refused(tmp_path, capsys, monkeypatch):
    import stages.formats.pcpnet_io as pcpnet_io

    monkeypatch.setattr(pcpnet_io, "LIST_LIMIT", 1 << 10)
    manifest = _pcpnet(tmp_path, lambda path: path.write_text("s100k\n" * 200))
    assert main(["plan", "--manifest", str(manifest), "--dataset", "p", "--cache", str(tmp_path / "cache")]) == 2
    assert _err(capsys) == [f"normals: error: {tmp_path / 'data' / 'test.txt'}: larger than 1 KiB (expected a list "
                            "file)"]


@pytest.mark.parametrize("kind", ["fifo", "device"])
def test_a_cloud_that_is_not_a_regular_file_is_refused_without_reading(tmp_path, capsys, kind):
    path = tmp_path / "c.xyz"
    if kind == "fifo":
        os.mkfifo(path)
    else:
        path.symlink_to("/dev/zero")
    assert main(["estimate", str(path), "--out", str(tmp_path / "o.ply")]) == 1
    words = "a FIFO (named pipe)" if kind == "fifo" else "a character device"
    assert _err(capsys) == [f"normals: error: {path}: is {words} (expected a point cloud file)"]
