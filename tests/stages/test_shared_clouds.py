"""One generated cloud, a training cloud of one dataset and a test cloud of another, in one cache: its queries (the
training pool in the first, the .pidx points in the second) are two stores under two keys, and the training role
keeps the key it had before the role entered it."""
import numpy as np

from pipeline.api import Workspace
from pipeline.keys import key_of
from stages.app import PIPELINE, SHIPPED_MANIFEST

FIELDS = "points: 2000\npidx: 80\nanalytic: []\ntrain_noise: [0.0]\n"


def _workspace(tmp_path) -> Workspace:
    manifest = tmp_path / "two.yaml"
    entry = "".join(f"    {line}\n" for line in FIELDS.splitlines())
    manifest.write_text("datasets:\n"
                        "  trains:\n    kind: generated\n" + entry + "    train: [torus]\n    test: [d20]\n"
                        "  tests:\n    kind: generated\n" + entry + "    train: [d20]\n    test: [torus]\n")
    return Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest], tmp_path / "cache")


def test_a_cloud_trained_on_in_one_dataset_and_tested_in_another_gets_each_roles_queries(tmp_path):
    ws = _workspace(tmp_path)
    params = {"queries": {"pool": 100}}
    for dataset in ("trains", "tests"):
        ws.run([dataset], only=["queries"], params=params)
    pool = ws.open("queries", "trains", "torus2k", params=params)["ids"]
    tested = ws.open("queries", "tests", "torus2k", params=params)["ids"]
    pidx = ws.open("source", "tests", "torus2k", params=params)["pidx"]
    assert len(pool) == 100 and np.array_equal(tested, pidx) and len(tested) == 80
    units = {d: next(i for i in ws.plan([d], only=["queries"], params=params)
                     if i.unit.stage == "queries" and i.unit.member == "torus2k") for d in ("trains", "tests")}
    assert units["trains"].key != units["tests"].key
    assert units["trains"].provenance["extra"] is None and units["tests"].provenance["extra"] == {"role": "test"}
    assert key_of(units["trains"].provenance) == units["trains"].key
