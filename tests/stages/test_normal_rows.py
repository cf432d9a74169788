"""The normal-rows contract: identities render today's labels, selectors pick rows by identity, and a provider
stage known only to this module (registered in a test pipeline) reaches evaluate, orient, the tables store and the
report's tables; a second report with nothing changed computes and draws nothing."""
import dataclasses

import numpy as np
import pandas as pd
import pytest

from pipeline.api import Workspace
from pipeline.errors import SetupError
from pipeline.stage import Dep, NoParams, Result, Stage
from stages import normal_rows
from stages.app import PIPELINE, SHIPPED_MANIFEST
from stages.commands import report, report_figures
from stages.dag.baseline import BaselineParams, method_rows
from stages.dag.orient import OrientParams
from stages.normal_rows import KIND, OUTPUT, Row, declare_family, matches, rows_result
from stages.selectors import is_test_shape

PARAMS = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 100},
          "baseline": {"pca_k": [18, 112]}, "pca_frames": {"k": 128}, "train": {"epochs": 1}}
NETWORK = Row("network", train="Ours(N) [quick]")


def test_identities_render_the_committed_labels():
    assert [r.label for r in method_rows(BaselineParams())] == ["PCA (k=18)", "PCA (k=112)", "PCA (k=450)",
                                                                "Jet (k=112)"]
    assert NETWORK.label == "Ours(N) [quick]"
    assert Row("pca", {"k": 112}).oriented_by("mst").label == "PCA (k=112) + MST"
    assert NETWORK.oriented_by("neural_gf").label == "Ours(N) [quick] + NGF-sign"
    assert Row("imported", name="MyNet").oriented_by("mst").label == "MyNet + MST"
    assert Row("toy", {"sign": -1}).label == "toy (sign=-1)"


def test_identities_round_trip_through_json():
    row = Row("jet", {"k": 112, "degree": 2}).oriented_by("mst")
    assert Row.from_json(row.to_json()) == row and row.source == Row("jet", {"k": 112, "degree": 2})


def test_default_sources_pick_the_rows_the_label_prefixes_picked():
    rows = [*method_rows(BaselineParams(pca_k=(18, 112, 1120, 450))), NETWORK, Row("network", train="Ours(S) [cpu]"),
            Row("imported", name="PCA (k=112) exported"), NETWORK.oriented_by("mst")]
    picked = [r.label for r in rows if any(matches(r, s) for s in OrientParams().sources)]
    assert picked == ["PCA (k=112)", "Ours(N) [quick]", "Ours(S) [cpu]"]  # never an oriented or imported row


def test_a_selector_names_a_family_and_param_values():
    assert normal_rows.parse_selector("jet:k=112,degree=2") == ("jet", {"k": "112", "degree": "2"})
    assert matches(Row("jet", {"k": 112, "degree": 2}), "jet:degree=2")
    assert not matches(Row("jet", {"k": 112, "degree": 2}), "jet:degree=3")
    assert not matches(Row("pca", {"k": 112}), "pca:radius=1")  # a param the row does not have


@pytest.mark.parametrize("selector", ["", ":k=1", "pca:k", "pca:=3", "PCA (k=112)", "Ours"])
def test_a_malformed_selector_is_refused(selector):
    with pytest.raises(ValueError, match=r"^row selector .*: expected FAMILY or FAMILY:PARAM=VALUE\[,PARAM=VALUE\]$"):
        normal_rows.parse_selector(selector)


def test_a_bad_orient_source_is_a_setup_error(tmp_path):
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST], tmp_path / "cache")
    with pytest.raises(SetupError, match=r"^-p orient\.sources"):
        ws.plan(["synth-mini"], params={"orient": {"sources": ["pca:k"]}})


def test_an_oriented_row_must_name_its_source():
    with pytest.raises(ValueError, match="an oriented row names its source row"):
        Row("pca", {"k": 1}, orientation="mst")


# A provider this module alone knows: the GT normals at the evaluation points, negated (family "toy").
def _toy(ctx, params) -> Result:
    source = ctx.load("source")
    return rows_result([Row("toy", {"sign": -1})], -source["normals"][source["pidx"]][None], len(source["pidx"]))

TOY = Stage("toy_rows", 1, _toy, (OUTPUT,), params=NoParams, deps=(Dep("source"),), applies=is_test_shape,
            provides=(KIND,))
declare_family("toy", ("sign",))  # so that orient.sources may select it
WITH_TOY = dataclasses.replace(PIPELINE, stages=(*PIPELINE.stages, TOY))


@pytest.fixture(scope="module")
def toy_ws(tmp_path_factory):
    root = tmp_path_factory.mktemp("rows")
    manifest = root / "tiny.yaml"
    manifest.write_text("datasets:\n  tiny:\n    kind: generated\n    points: 2000\n    pidx: 80\n    train: [torus]\n"
                        "    test: [d20]\n    analytic: [sphere_analytic]\n    train_noise: [0.0]\n")
    ws = Workspace(WITH_TOY, [SHIPPED_MANIFEST, manifest], root / "cache")
    params = {**PARAMS, "orient": {"sources": ["pca:k=112", "toy"]}}
    return ws, params, root


def test_a_registered_provider_reaches_evaluate_orient_and_the_tables(toy_ws, monkeypatch, capsys):
    ws, params, root = toy_ws
    out = root / "report"
    files = report.write_report(ws, "tiny", out, params, maps=1, scheduler="sync")
    ev = ws.open("evaluate", "tiny", "d202k_noise_white_1.00e-01", params=params)
    assert ev.attrs["methods"] == ["PCA (k=18)", "PCA (k=112)", "Jet (k=112)", "Ours(N) [quick]",
                                   "PCA (k=112) + MST", "toy (sign=-1) + MST", "toy (sign=-1)"]
    assert ev.attrs["rmse"]["toy (sign=-1)"] < 1e-3 and ev.attrs["flipped"]["toy (sign=-1)"]
    tables = ws.open("tables", "tiny", params=params)
    assert "toy (sign=-1)" in tables.attrs["methods"]
    table1 = pd.read_csv(out / "table1_unoriented.csv", index_col=0)
    table2 = pd.read_csv(out / "table2_oriented.csv", index_col=0)
    assert table1.loc["toy (sign=-1)", "Average"] == pytest.approx(0.0, abs=1e-3)
    assert "toy (sign=-1) + MST" in table2.index and "toy (sign=-1) + MST" not in table1.index
    measured = [m for m in table2.index if not m.endswith(", quoted)")]
    assert measured[-2:] == ["PCA (k=112) + MST", "toy (sign=-1) + MST"]  # oriented rows after the unoriented
    before = {f: f.read_bytes() for f in files}

    # nothing changed: no unit runs and no figure is drawn again
    def refuse(*args, **kwargs):
        raise AssertionError("a cached report computed or drew something")

    monkeypatch.setattr(ws, "run", refuse)
    monkeypatch.setattr(report, "plot_pgp", refuse)
    monkeypatch.setattr(report_figures, "plot_error_map", refuse)
    again = report.write_report(ws, "tiny", out, params, maps=1, scheduler="sync")
    assert again == files and {f: f.read_bytes() for f in again} == before


def test_figures_are_drawn_again_when_what_they_show_changes(toy_ws, monkeypatch):
    ws, params, root = toy_ws
    out = root / "report"
    report.write_report(ws, "tiny", out, params, maps=1, scheduler="sync")
    drawn = []
    monkeypatch.setattr(report, "plot_pgp", lambda *a, **k: drawn.append("pgp"))
    monkeypatch.setattr(report_figures, "plot_error_map", lambda *a, **k: drawn.append("map"))
    report.write_report(ws, "tiny", out, params, maps=1, scheduler="sync")
    assert drawn == []
    (out / "pgp.png").write_bytes((out / "pgp.png").read_bytes().replace(b"normals-inputs", b"normals-inputz"))
    report.write_report(ws, "tiny", out, params, maps=1, scheduler="sync")
    assert drawn == ["pgp"]
    assert np.isfinite(ws.open("tables", "tiny", params=params)["metrics"]).all()
