"""The ``denoise`` and ``denoise_tables`` stages on the tiny generated dataset: no unit unless columns are named;
then only those columns' clouds are denoised, only the providers named are read (no network is trained for
``providers=[baseline]``), and the ground-truth row brings the points closer to the clean twin."""
import numpy as np
import pytest

from pipeline.api import Workspace
from pipeline.errors import SetupError
from stages.app import PIPELINE, main
from tests.tiny import tiny_dataset

FIELDS = "points: 2000\npidx: 100\ntrain: [torus]\ntest: [ball]\nanalytic: []\ntrain_noise: [0.0, 0.05]"
BASE = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 100}, "train": {"epochs": 1}}
ASKED = {**BASE, "baseline": {"pca_k": [18]}, "denoise_tables": {"columns": ["1.2%"]},
         "denoise": {"providers": ["baseline"], "sources": ["pca:k=18", "truth"]}}
NOISY = "ball2k_noise_white_1.00e-01"


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Workspace:
    return tiny_dataset(tmp_path_factory.mktemp("denoise"), FIELDS)[0]


def test_no_unit_unless_columns_are_named(ws):
    assert not [i for i in ws.plan(["tiny"], params=BASE) if i.unit.stage in ("denoise", "denoise_tables")]


def test_the_named_columns_clouds_and_providers_only(ws):
    plan = ws.plan(["tiny"], only=["denoise_tables"], params=ASKED)
    assert {i.unit.member for i in plan if i.unit.stage == "denoise"} == {NOISY}
    assert {i.unit.stage for i in plan} >= {"baseline", "source", "denoise"}
    assert not {i.unit.stage for i in plan} & {"train", "predict", "orient", "evaluate"}
    denoise = next(i for i in plan if i.unit.stage == "denoise")
    assert set(denoise.deps) == {"source", "clean", "baseline"}
    with pytest.raises(SetupError, match="denoise_tables.columns: dataset 'tiny' has no column '3%'"):
        ws.plan(["tiny"], only=["denoise_tables"], params={**ASKED, "denoise_tables": {"columns": ["3%"]}})
    two = {**ASKED, "denoise_tables": {"columns": ["0.6%", "1.2%"], "shapes": ["ball2k"]}}
    assert len([i for i in ws.plan(["tiny"], only=["denoise_tables"], params=two) if i.unit.stage == "denoise"]) == 2
    with pytest.raises(SetupError, match=r"denoise_tables.shapes: no cloud of shape 'ball' in columns 0.6%, 1.2% "
                                         r"\(shapes: ball2k\)"):
        ws.plan(["tiny"], only=["denoise_tables"], params={**two, "denoise_tables": {**two["denoise_tables"],
                                                                                     "shapes": ["ball"]}})


def test_ground_truth_normals_bring_the_points_to_the_clean_twin(ws, tmp_path, capsys):
    assert ws.run(["tiny"], only=["denoise_tables"], params=ASKED, scheduler="sync").ok
    store = ws.open("denoise", "tiny", NOISY, params=ASKED)
    assert store.attrs["methods"] == ["PCA (k=18)", "ground truth"]
    metrics = store.attrs["metrics"]["ground truth"]
    assert metrics["mean_after"] < metrics["mean_before"] / 3  # measured 4.7x (PCA k=18: 3.2x)
    assert store["points"].shape == (2, 2000, 3) and store["features"].dtype == np.uint8
    assert metrics["rmse_before"] < 1e-3 and metrics["rmse_after"] < store.attrs["metrics"]["PCA (k=18)"]["rmse_after"]
    tables = ws.open("denoise_tables", "tiny", params=ASKED)
    assert tables["metrics"].shape == (2, 8)
    # exactly the declared arrays, and the same bits from a second cache
    declared = PIPELINE.stage("denoise").outputs
    assert sorted(store.arrays) == sorted(o.name for o in declared)
    again = Workspace(PIPELINE, ws.manifest_paths, tmp_path / "again")
    assert again.run(["tiny"], only=["denoise_tables"], params=ASKED, scheduler="sync").ok
    assert again.open("denoise", "tiny", NOISY, params=ASKED).arrays == store.arrays
    assert again.open("denoise_tables", "tiny", params=ASKED).arrays == tables.arrays
    code = main(["inspect", "denoise_tables", "--dataset", "tiny", "--cache", str(ws.cache.root),
                 "--manifest", str(ws.manifest_paths[-1]), "--out", str(tmp_path),
                 *[f"-p{k}.{f}={v}" for k, fields in ASKED.items() for f, v in fields.items()]])
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / "denoise_table.md").read_text().count("| ground truth | 1.2% |") == 1
    assert (tmp_path / f"denoise_{NOISY}.png").stat().st_size > 10_000
