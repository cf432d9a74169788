"""Baselines, evaluation and the paper tables on a tiny generated dataset, checked against independent numpy; and
`normals estimate` / `import-normals` on users' files."""
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.api import Workspace
from stages.app import PIPELINE, SHIPPED_MANIFEST, main
from stages.formats.cloud_io import read_cloud, write_normals
from stages.ops.estimate import estimate_normals
from tests.tiny import tiny_workspace

PARAMS = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 100},
          "baseline": {"pca_k": [18, 112]}, "pca_frames": {"k": 128}, "train": {"epochs": 1}}
P = ["-p", "knn.k=128", "-p", "global_sampling.r=128", "-p", "queries.pool=100", "-p", "baseline.pca_k=[18,112]",
     "-p", "pca_frames.k=128", "-p", "train.epochs=1"]


def _unoriented(pred, gt):
    pred = pred / np.linalg.norm(pred, axis=1, keepdims=True)
    gt = gt / np.linalg.norm(gt, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.abs((pred * gt).sum(1)), 0, 1)))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    ws, manifest = tiny_workspace(root, "points: 2000\npidx: 80\ntrain: [torus]\ntest: [d20]\n"
                                  "analytic: [sphere_analytic]\ntrain_noise: [0.0]", PARAMS, only=("evaluate",))
    return ws, manifest, root


def test_evaluate_matches_an_independent_computation(tiny):
    ws = tiny[0]
    for shape in ("d202k_noise_white_1.00e-01", "sphere_analytic2k", "d202k_ddist_minmax"):
        ev = ws.open("evaluate", "tiny", shape, params=PARAMS)
        source = ws.open("source", "tiny", shape)
        baseline = ws.open("baseline", "tiny", shape, params=PARAMS)
        gt = source["normals"][source["pidx"]].astype(np.float64)
        assert ev.attrs["methods"] == ["PCA (k=18)", "PCA (k=112)", "Jet (k=112)", "Ours(N) [quick]",
                                       "PCA (k=112) + MST", "Ours(N) [quick] + MST"]
        predicted = ws.open("predict", "tiny", shape, params=PARAMS)["normals"]
        for m, method in enumerate(ev.attrs["methods"]):
            if m > 3:
                break
            pred = baseline["normals"][m] if m < 3 else predicted[0]
            angles = _unoriented(pred.astype(np.float64), gt)
            assert np.allclose(ev["unoriented"][m], angles, atol=1e-3)
            assert ev.attrs["rmse"][method] == pytest.approx(np.sqrt(np.mean(angles ** 2)), abs=1e-3)
            assert np.allclose(ev["pgp"][m], [(angles < a).mean() for a in range(31)], atol=1e-6)


def test_cnd_reference_is_the_clean_twins_normal_at_the_nearest_clean_point(tiny):
    ws = tiny[0]
    noisy, clean = (ws.open("source", "tiny", s) for s in ("d202k_noise_white_1.00e-01", "d202k"))
    ev = ws.open("evaluate", "tiny", "d202k_noise_white_1.00e-01", params=PARAMS)
    pred = ws.open("baseline", "tiny", "d202k_noise_white_1.00e-01", params=PARAMS)["normals"][1]
    query = noisy["points"][noisy["pidx"]].astype(np.float64)
    nearest = np.argmin(((query[:, None] - clean["points"][None].astype(np.float64)) ** 2).sum(2), axis=1)
    assert np.allclose(ev["cnd"][1], _unoriented(pred.astype(np.float64), clean["normals"][nearest]), atol=1e-3)
    same = ws.open("evaluate", "tiny", "d202k_ddist_minmax", params=PARAMS)
    assert np.array_equal(same["cnd"], same["unoriented"])  # a clean shape is its own twin: CND = RMSE


def test_pca_on_the_analytic_sphere_is_nearly_radial(tiny):
    ev = tiny[0].open("evaluate", "tiny", "sphere_analytic2k", params=PARAMS)
    assert ev.attrs["rmse"]["PCA (k=18)"] < 3.0


def test_report_tables_are_column_means_of_per_shape_rmse(tiny, capsys):
    ws, manifest, root = tiny
    out = root / "report"
    assert main(["report", "--manifest", str(manifest), "--dataset", "tiny", "--cache", str(ws.cache.root), *P,
                 "--out", str(out), "--maps", "1"]) == 0
    assert "Table 1: unoriented normal RMSE" in capsys.readouterr().out
    per_shape = pd.read_csv(out / "per_shape.csv", keep_default_na=False)  # the column named None is not missing
    assert set(per_shape.columns) == {"method", "shape", "column", "rmse", "oriented_rmse", "cnd_rmse"}
    assert len(per_shape) == 6 * (2 * 4 + 1 * 2)  # 6 methods x (2 shapes x 4 noise columns + d20 x 2 density)
    for name, metric in (("table1_unoriented", "rmse"), ("table2_oriented", "oriented_rmse"),
                         ("table3_cnd", "cnd_rmse")):
        table = pd.read_csv(out / f"{name}.csv", index_col=0)
        expected = per_shape.groupby(["method", "column"])[metric].mean().unstack()
        measured = [m for m in table.index if not m.endswith(", quoted)")]
        oriented = {"PCA (k=112) + MST", "Ours(N) [quick] + MST"}
        # oriented rows only in Table 2 (orienting changes no unoriented error), after the unoriented rows
        assert set(measured) == (set(expected.index) if name == "table2_oriented" else set(expected.index) - oriented)
        assert name != "table2_oriented" or measured[-2:] == ["PCA (k=112) + MST", "Ours(N) [quick] + MST"]
        for method in measured:
            for column in expected.columns:
                assert table.loc[method, column] == pytest.approx(expected.loc[method, column], abs=1e-3)
            assert table.loc[method, "Average"] == pytest.approx(expected.loc[method].mean(), abs=1e-3)
        assert any(m.endswith(", quoted)") for m in table.index)
    assert (out / "pgp.png").is_file() and len(list(out.glob("errors_*.png"))) == 1
    md = (out / "table1_unoriented.md").read_text()
    assert "| PCA (PCPNet, quoted) | 12.29 |" in md


def test_imported_normals_join_the_tables(tiny, tmp_path, capsys):
    ws, manifest, _ = tiny
    gt_dir, flipped_dir = tmp_path / "gt", tmp_path / "flipped"
    gt_dir.mkdir(), flipped_dir.mkdir()
    view = ws.view("tiny")
    tests = [s for s in view.members if view.in_group(s, "test")]
    for shape in tests:
        source = ws.open("source", "tiny", shape)
        np.savetxt(gt_dir / f"{shape}.normals", source["normals"], fmt="%.6f")  # N rows
        np.savetxt(flipped_dir / f"{shape}.normals", -source["normals"][source["pidx"]], fmt="%.6f")  # P rows
    to = tmp_path / "mine.yaml"
    common = ["--manifest", str(manifest), "--dataset", "tiny", "--cache", str(ws.cache.root), "--to", str(to)]
    assert main(["import-normals", str(gt_dir), "--method", "GT", *common]) == 0
    assert main(["import-normals", str(flipped_dir), "--method", "flipped GT", *common]) == 0
    assert f"normals of {len(tests)} of {len(tests)} test shapes imported" in capsys.readouterr().out
    mine = Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest, to], ws.cache.root)
    assert mine.run(datasets=["tiny"], params=PARAMS, only=["evaluate"], scheduler="sync").ok
    ev = mine.open("evaluate", "tiny", "d202k_noise_white_5.00e-02", params=PARAMS)
    assert ev.attrs["methods"][-2:] == ["GT", "flipped GT"]
    assert ev.attrs["rmse"]["GT"] < 1e-3 and ev.attrs["oriented_rmse"]["GT"] < 1e-3
    assert ev.attrs["rmse"]["flipped GT"] < 1e-3 and ev.attrs["flipped"]["flipped GT"]
    assert ev.attrs["oriented_rmse"]["flipped GT"] < 1e-3  # the global flip rule undoes a flipped shape
    assert not ev.attrs["flipped"]["GT"]


def test_imported_file_with_wrong_row_count_fails_its_unit(tiny, tmp_path):
    ws, manifest, _ = tiny
    folder = tmp_path / "short"
    folder.mkdir()
    view = ws.view("tiny")
    for shape in (s for s in view.members if view.in_group(s, "test")):
        np.savetxt(folder / f"{shape}.normals", np.tile([0.0, 0.0, 1.0], (7, 1)))
    extra = tmp_path / "m.yaml"
    extra.write_text(f"datasets:\n  tiny:\n    kind: generated\n    points: 2000\n    pidx: 80\n    train: [torus]\n"
                     f"    test: [d20]\n    analytic: [sphere_analytic]\n    train_noise: [0.0]\n"
                     f"    imported: {{short: {folder}}}\n")
    mine = Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest, extra], ws.cache.root)
    report = mine.run(datasets=["tiny"], params=PARAMS, only=["imported"], scheduler="sync", keep_going=True)
    assert report.failures
    assert "7 rows; expected 2000 (every point) or 80 (the .pidx points)" in report.failures[0].error


def test_baseline_k_beyond_the_cached_knn_fails_clearly(tiny):
    ws = tiny[0]
    report = ws.run(datasets=["tiny"], params={**PARAMS, "baseline": {"pca_k": [18, 200]}}, only=["baseline"],
                    scheduler="sync", keep_going=True)
    assert report.failures and "needs knn.k >= 200; the cached kNN has k = 128" in report.failures[0].error


def test_estimate_pca_on_a_sphere_is_radial_and_round_trips_through_ply(tmp_path):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(3000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    np.savetxt(tmp_path / "s.xyz", points, fmt="%.6f")
    assert main(["estimate", str(tmp_path / "s.xyz"), "--k", "30", "--out", str(tmp_path / "s.ply")]) == 0
    import trimesh

    cloud = trimesh.load(tmp_path / "s.ply")
    assert np.allclose(cloud.vertices, points, atol=1e-6)
    header = (tmp_path / "s.ply").read_bytes().split(b"end_header\n")[0].decode()
    # text points are not float32 values, so they are kept as float64; the normals are float32
    assert "property double x" in header and "property float nx" in header
    rows = np.dtype([(a, "<f8") for a in "xyz"] + [("n" + a, "<f4") for a in "xyz"])
    body = np.frombuffer((tmp_path / "s.ply").read_bytes()[len(header) + len("end_header\n"):], dtype=rows)
    assert (np.stack([body[a] for a in "xyz"], axis=1) == np.loadtxt(tmp_path / "s.xyz")).all()
    normals = np.stack([body["n" + a] for a in "xyz"], axis=1)
    assert np.abs((normals * points).sum(1)).min() > 0.99
    jet = estimate_normals(points, "jet", 30)
    assert np.abs((jet * points).sum(1)).min() > 0.999
    # the threaded leaf-order blocks give exactly the one-shot computation over the whole kNN
    from stages.ops.baselines import pca_normals
    from stages.ops.knn import KnnIndex

    index = KnnIndex(points)
    whole = pca_normals(index.points, index.query(np.arange(3000), 30).idx, 30)
    np.testing.assert_array_equal(estimate_normals(points, "pca", 30), whole)


def test_pcd_ascii_and_binary_are_read(tmp_path):
    points = np.arange(12, dtype=np.float32).reshape(4, 3)
    head = "VERSION .7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH 4\nHEIGHT 1\nPOINTS 4\n"
    rows = "".join(f"{x} {y} {z} 7\n" for x, y, z in points)
    (tmp_path / "a.pcd").write_text(head + "DATA ascii\n" + rows)
    assert np.array_equal(read_cloud(tmp_path / "a.pcd"), points)
    records = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    records["x"], records["y"], records["z"] = points.T
    (tmp_path / "b.pcd").write_bytes((head + "DATA binary\n").encode() + records.tobytes())
    assert np.array_equal(read_cloud(tmp_path / "b.pcd"), points)
    (tmp_path / "c.pcd").write_bytes((head + "DATA binary\n").encode() + records.tobytes()[:20])
    with pytest.raises(Exception, match=r"c\.pcd: PCD header announces 4 points, the binary data holds 1 and 4 bytes "
                                        r"more \(16 bytes each\)$"):
        read_cloud(tmp_path / "c.pcd")


def test_estimate_errors_are_one_line(tmp_path, capsys):
    (tmp_path / "junk.ply").write_bytes(b"not a ply at all")
    assert main(["estimate", str(tmp_path / "junk.ply")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("normals: error: ") and "junk.ply" in err and "\n" not in err
    write_normals(tmp_path / "few.xyz", np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]]),
                  np.zeros((5, 3)))
    assert main(["estimate", str(tmp_path / "few.xyz"), "--k", "10"]) == 1
    assert "k must be in [3, N=5] for pca; got 10" in capsys.readouterr().err


def test_inspect_train_summarises_the_log_and_draws_the_curve(tiny, capsys):
    ws, manifest, root = tiny
    out = root / "train-report"
    assert main(["inspect", "train", "--manifest", str(manifest), "--dataset", "tiny", "--cache", str(ws.cache.root),
                 *P, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith("Ours(N) [quick]: 1 epochs, ") and "data wait" in text
    log = pd.read_csv(out / "training_log.csv")
    store = ws.open("train", "tiny", params=PARAMS)
    assert np.allclose(log[store.attrs["log_columns"]].to_numpy(), store["log"], rtol=1e-5)
    assert (out / "training_curve.png").read_bytes()[:4] == b"\x89PNG"


def test_predicted_normals_do_not_depend_on_the_batch_size(tiny, monkeypatch):
    import stages.training.inference as predict
    from stages.ops.patches import ShapeArrays

    ws, shape = tiny[0], "d202k_noise_white_1.00e-01"
    trained = ws.open("train", "tiny", params=PARAMS)
    network = trained.attrs["config"]["network"]
    k, r = network["patch_points"], network["global_points"]
    load = {s: ws.open(s, "tiny", shape, params=PARAMS) for s in ("source", "queries", "knn", "pca_frames",
                                                                    "global_sampling")}
    arrays = ShapeArrays(load["source"]["points"], load["source"]["normals"], load["queries"]["ids"],
                         load["knn"]["idx"][:, :k], load["pca_frames"]["radius"], load["pca_frames"]["frames"],
                         np.ascontiguousarray(load["global_sampling"]["idx"][:1, :, :r]),
                         load["global_sampling"]["dmax"])
    monkeypatch.setattr(predict, "BATCH", 7)
    odd = predict.predict_normals(predict.load_network(trained), arrays, network["global_branch"])
    stored = ws.open("predict", "tiny", shape, params=PARAMS)["normals"][0]
    np.testing.assert_allclose(odd, stored, atol=1e-6)


def test_mst_orientation_makes_the_oriented_error_the_unoriented_one(tiny):
    ws = tiny[0]
    ev = ws.open("evaluate", "tiny", "sphere_analytic2k", params=PARAMS)
    oriented, unoriented = ev.attrs["oriented_rmse"], ev.attrs["rmse"]
    assert oriented["PCA (k=112)"] > 60  # canonical signs point half the sphere inward
    assert oriented["PCA (k=112) + MST"] == pytest.approx(unoriented["PCA (k=112)"], abs=1e-3)
    normals = ws.open("orient", "tiny", "sphere_analytic2k", params=PARAMS)["normals"][0]
    source = ws.open("source", "tiny", "sphere_analytic2k")
    dots = (normals * source["points"][source["pidx"]]).sum(1)
    assert (dots > 0).all() or (dots < 0).all()


def test_estimate_orients_with_mst(tmp_path):
    rng = np.random.default_rng(1)
    points = rng.normal(size=(2000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    np.savetxt(tmp_path / "s.xyz", points, fmt="%.6f")
    assert main(["estimate", str(tmp_path / "s.xyz"), "--k", "20", "--orient", "mst",
                 "--out", str(tmp_path / "o.xyz")]) == 0
    normals = np.loadtxt(tmp_path / "o.normals")
    dots = (normals * points).sum(1)
    assert (dots > 0).all() or (dots < 0).all()


def test_trained_experiments_join_table1_and_the_ablation_table(tiny, capsys):
    """Runs last in this module: it adds models to the tiny cache that the row counts above do not expect."""
    ws, manifest, root = tiny
    common = ["--manifest", str(manifest), "--dataset", "tiny", "--cache", str(ws.cache.root), *P]
    assert main(["experiments", *common]) == 0
    listing = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()}
    assert "not trained" not in listing["ours_n"] and "not trained" in listing["ours_s"]
    assert main(["experiments", *common, "--run", "ours_s", "t4_baseline"]) == 0
    capsys.readouterr()
    out = root / "experiments-report"
    assert main(["report", *common, "--out", str(out), "--maps", "0"]) == 0
    printed = capsys.readouterr().out
    assert "experiments not trained" in printed and "t4_qstn" in printed and "ours_s," not in printed
    table1 = pd.read_csv(out / "table1_unoriented.csv", index_col=0)
    assert {"Ours(N) [quick]", "Ours(S) [quick]"} <= set(table1.index)
    assert "Ours(S) [quick] + MST" in pd.read_csv(out / "table2_oriented.csv", index_col=0).index
    assert "Ours (unweighted) [quick, no QSTN, lambda_z=0, consistency=mse]" not in table1.index  # Table 4 only
    ablation = pd.read_csv(out / "table4_ablation.csv", index_col=0)
    assert list(ablation.index) == ["two branch: baseline", "+ surface confidence (sigma_S = 0.05)"]  # = ours_s
    t4 = {"train": {**PARAMS["train"], "weighting": "none", "qstn": False, "lambda_z": 0.0, "consistency": "mse"}}
    params = {**PARAMS, **t4}
    label = ws.open("train", "tiny", params=params).attrs["label"]
    rmse = pd.DataFrame([{"column": c,
                          "rmse": ws.open("evaluate", "tiny", u.member, params=params).attrs["rmse"][label]}
                         for u in ws.units("evaluate", "tiny")
                         for c in ws.open("evaluate", "tiny", u.member, params=params).attrs["columns"]])
    expected = rmse.groupby("column")["rmse"].mean()
    assert ablation.loc["two branch: baseline", "Average"] == pytest.approx(expected.mean(), abs=1e-3)
    assert ablation.loc["two branch: baseline", "Average (PCPNet, quoted)"] == 9.97
    assert "Not trained:" in (out / "table4_ablation.md").read_text()
    # Figure 1 (B): D is the Ours(N) model the plain run trained; A, B, C are not trained here
    strategies = pd.read_csv(out / "fig1_strategies.csv", index_col=0)
    assert list(strategies.index) == ["D: confidence weighted (Ours(N))"]
    assert strategies.loc["D: confidence weighted (Ours(N))", "Average"] == pytest.approx(
        table1.loc["Ours(N) [quick]", "Average"], abs=1e-3)
    assert "Not trained: fig1_a, fig1_b, fig1_c." in (out / "fig1_strategies.md").read_text()


def test_poisson_from_radial_normals_recovers_the_sphere():
    pytest.importorskip("pymeshlab", reason="Poisson reconstruction is the optional extra normals[poisson]")
    from stages.commands.reconstruct import poisson_mesh, surface_distances

    rng = np.random.default_rng(2)
    points = rng.normal(size=(4000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    vertices, faces = poisson_mesh(points, points, depth=6)
    radius = np.linalg.norm(vertices, axis=1)
    assert len(faces) > 1000 and np.abs(radius - 1).max() < 0.05
    scores = surface_distances(vertices, points, points)
    assert scores["mesh_to_clean"] < 0.01 and scores["clean_to_mesh"] < 0.01


def test_reconstruct_writes_a_mesh_per_oriented_row(tiny, capsys):
    pytest.importorskip("pymeshlab", reason="Poisson reconstruction is the optional extra normals[poisson]")
    ws, manifest, root = tiny
    out = root / "poisson"
    assert main(["reconstruct", "--manifest", str(manifest), "--dataset", "tiny", "--cache", str(ws.cache.root), *P,
                 "--shape", "sphere_analytic2k", "--method", "PCA (k=112) + MST", "--depth", "5",
                 "--out", str(out)]) == 0
    scores = pd.read_csv(out / "poisson_sphere_analytic2k.csv")
    assert list(scores["method"]) == ["PCA (k=112) + MST"] and scores["mesh_to_clean"].iloc[0] < 0.02
    assert (out / "poisson_sphere_analytic2k.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "poisson_sphere_analytic2k_0.ply").is_file()
    assert main(["reconstruct", "--manifest", str(manifest), "--dataset", "tiny", "--cache", str(ws.cache.root), *P,
                 "--shape", "sphere_analytic2k", "--method", "nope", "--out", str(out)]) == 2
    assert "no oriented row 'nope'" in capsys.readouterr().err


def test_exported_model_estimates_a_users_cloud_as_the_predict_stage_does(tiny, tmp_path, capsys):
    import zlib

    from stages.formats.model_file import load_model_file
    from stages.training.inference import cloud_normals

    ws, manifest, _ = tiny
    common = ["--manifest", str(manifest), "--dataset", "tiny", "--cache", str(ws.cache.root), *P]
    assert main(["export-model", *common, "--out", str(tmp_path / "m.pt")]) == 0
    assert "Ours(N) [quick]" in capsys.readouterr().out
    model = load_model_file(tmp_path / "m.pt")
    assert model.r_prime == 128 and model.label == "Ours(N) [quick]"
    shape = "d202k_noise_white_1.00e-01"
    source = ws.open("source", "tiny", shape)
    from stages.dag.global_sampling import GlobalSamplingParams

    seed = [GlobalSamplingParams().seed, zlib.crc32(shape.encode())]
    normals = cloud_normals(source["points"], model, seed=seed)
    stored = ws.open("predict", "tiny", shape, params=PARAMS)["normals"][0]
    np.testing.assert_allclose(normals[source["pidx"]], stored, atol=2e-4)
    np.savetxt(tmp_path / "c.xyz", source["points"], fmt="%.6f")
    assert main(["estimate", str(tmp_path / "c.xyz"), "--method", "model", "--checkpoint", str(tmp_path / "m.pt"),
                 "--out", str(tmp_path / "c.ply")]) == 0
    assert "Ours(N) [quick]" in capsys.readouterr().out
    (tmp_path / "junk.pt").write_bytes(b"nope")
    assert main(["estimate", str(tmp_path / "c.xyz"), "--method", "model", "--checkpoint",
                 str(tmp_path / "junk.pt")]) == 1
    err = capsys.readouterr().err
    assert "junk.pt: not a readable torch file" in err and "\n" not in err.strip()
    assert main(["estimate", str(tmp_path / "c.xyz"), "--method", "pca", "--checkpoint", str(tmp_path / "m.pt")]) == 2


def test_a_plan_restricted_to_a_stage_is_the_full_plan_of_that_stages_closure(tiny):
    """Every stage of the real pipeline, with what the fixture's run cached (evaluate and upstream reused, tables and
    orient missing), also under changed parameters and forcing."""
    from tests.pipeline.test_plan_closure import assert_restricted_plans_match

    ws = tiny[0]
    assert_restricted_plans_match(ws, ["tiny"], PARAMS)
    assert_restricted_plans_match(ws, ["tiny"], {**PARAMS, "confidence": {"sigma_n": 0.03}}, force=["knn"])


def test_the_main_job_ends_with_table_1_of_the_rows_that_exist(tiny, tmp_path, capsys, monkeypatch):
    """``normals run``'s result: the measured rows of Table 1 (column means of the evaluate stage's per-shape RMSE,
    no quoted rows, no oriented rows), the same in --json, and the report files under reports/<dataset>."""
    import json

    ws, manifest, _ = tiny
    monkeypatch.chdir(tmp_path)
    argv = ["run", "--manifest", str(manifest), "--dataset", "tiny", "--cache", str(ws.cache.root), *P]
    assert main([*argv, "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    table = result["result"]["tiny"]
    per_column: dict[tuple[str, str], list[float]] = {}
    for unit in ws.units("evaluate", "tiny"):
        store = ws.open("evaluate", "tiny", unit.member, params=PARAMS)
        for method, value in store.attrs["rmse"].items():
            for column in store.attrs["columns"]:
                per_column.setdefault((method, column), []).append(value)
    unoriented = {m for m, _ in per_column if not m.endswith(" + MST")}
    assert set(table) == unoriented
    for (method, column), values in per_column.items():
        if method in unoriented:
            assert table[method][column] == pytest.approx(np.mean(values), abs=1e-3)
    assert {Path(f).name for f in result["files"]} >= {"table1_unoriented.md", "pgp.png"}
    assert (tmp_path / "reports" / "tiny" / "table1_unoriented.md").is_file()
    assert main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert " reused in " in lines[0] and "computed" not in lines[0]
    assert lines[1].startswith("tiny: unoriented normal RMSE") and "Average" in lines[2]
    assert any(line.startswith("PCA (k=112) ") for line in lines) and not any("quoted" in line for line in lines)


def test_a_test_only_dataset_is_predicted_by_the_other_datasets_network_without_retraining(tiny, tmp_path):
    ws, manifest, root = tiny
    extra = tmp_path / "other.yaml"
    extra.write_text("datasets:\n  other:\n    kind: generated\n    points: 2000\n    pidx: 80\n    train: []\n"
                     "    test: [ball]\n    analytic: []\n")
    mine = Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest, extra], root / "cache")
    params = {**PARAMS, "predict": {"model": "tiny"}}
    plan = mine.plan(["other"], only=["predict"], params=params)
    actions = {str(i.unit): i.action for i in plan}
    assert actions["train:tiny"] == "reuse" and "train:other" not in actions
    assert {u for u, a in actions.items() if a == "run"} == {u for u in actions if u.startswith(tuple(
        f"{s}:other/" for s in ("source", "queries", "knn", "global_sampling", "pca_frames", "predict")))}
    shape = "ball2k_noise_white_1.00e-01"
    assert mine.run(plan=[i for i in plan if i.unit.member in (None, shape) or i.unit.dataset == "tiny"],
                    scheduler="sync").ok
    trained = mine.open("train", "tiny", params=PARAMS)
    stored = mine.open("predict", "other", shape, params=params)
    assert stored.attrs["methods"] == ws.open("predict", "tiny", "d202k", params=PARAMS).attrs["methods"]
    network = trained.attrs["config"]["network"]
    k, r = network["patch_points"], network["global_points"]
    load = {s: mine.open(s, "other", shape, params=params) for s in ("source", "queries", "knn", "pca_frames",
                                                                    "global_sampling")}
    # the test side's frames follow the model's profile, though 'other' trains nothing
    frames_item = next(i for i in plan if i.unit.stage == "pca_frames" and i.unit.dataset == "other")
    assert frames_item.derived == {"k": "dataset 'tiny' train.profile=quick"} and load["pca_frames"].attrs["k"] == k
    from stages.ops.patches import ShapeArrays
    from stages.training.inference import load_network, predict_normals
    arrays = ShapeArrays(load["source"]["points"], load["source"]["normals"], load["queries"]["ids"],
                         load["knn"]["idx"][:, :k], load["pca_frames"]["radius"], load["pca_frames"]["frames"],
                         np.ascontiguousarray(load["global_sampling"]["idx"][:1, :, :r]),
                         load["global_sampling"]["dmax"])
    expected = predict_normals(load_network(trained), arrays, network["global_branch"])
    np.testing.assert_array_equal(stored["normals"][0], expected)
    # without a model the test-only dataset has baseline rows and no predictions
    assert not [i for i in mine.plan(["other"], params=PARAMS) if i.unit.stage in ("predict", "train")]
