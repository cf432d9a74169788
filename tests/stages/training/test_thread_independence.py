"""The train stage's key and bytes do not depend on the environment's thread count, though the weights do depend
on the count torch uses: the stage fixes it (param ``threads``) and keys on the torch build."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.pipeline.helpers import REPO, file_bytes, zarr_read
from tests.tiny import tiny_workspace

PARAMS = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 100}, "pca_frames": {"k": 128},
          "train": {"epochs": 1}}
PREREQUISITES = ("source", "queries", "knn", "global_sampling", "pca_frames", "twin_match", "confidence")
# trains with each given ``threads`` param in the given cache; prints each run's key and store path
TRAIN = """
import json, sys
from pathlib import Path
from pipeline.api import Workspace
from stages.app import PIPELINE, SHIPPED_MANIFEST
root, params, counts = Path(sys.argv[1]), json.loads(sys.argv[2]), json.loads(sys.argv[3])
ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, root / "tiny.yaml"], root / "cache")
out = {}
for threads in counts:
    run_params = {**params, "train": {**params["train"], "threads": threads}}
    report = ws.run(datasets=["tiny"], params=run_params, only=["train"], scheduler="sync")
    assert report.ok, report.failures
    (result,) = [r for r in report.results if r.unit.stage == "train"]
    out[threads] = {"key": result.key, "store": str(ws.cache.store_path("train", result.key))}
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    root = tmp_path_factory.mktemp("threads")
    tiny_workspace(root, "points: 1000\npidx: 40\ntrain: [torus]\ntest: [d20]\ntrain_noise: [0.0]", PARAMS,
                   only=PREREQUISITES)
    return root


def _train_under(prepared, tmp_path, omp_threads: int, counts: list[int]) -> dict:
    root = tmp_path / f"omp{omp_threads}"
    shutil.copytree(prepared, root)
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": str(omp_threads),
           "MKL_NUM_THREADS": str(omp_threads)}
    done = subprocess.run([sys.executable, "-c", TRAIN, str(root), json.dumps(PARAMS), json.dumps(counts)],
                          cwd=REPO, env=env, capture_output=True, text=True, check=True)
    return {int(k): v for k, v in json.loads(done.stdout.strip().splitlines()[-1]).items()}


def test_key_and_bytes_are_the_same_under_one_and_two_environment_threads(prepared, tmp_path):
    one, two = _train_under(prepared, tmp_path, 1, [1]), _train_under(prepared, tmp_path, 2, [1, 2])
    assert one[1]["key"] == two[1]["key"]
    assert file_bytes(Path(one[1]["store"])) == file_bytes(Path(two[1]["store"]))
    # the count the stage fixes does decide the weights, so it is a keyed param and the check above is not vacuous
    assert two[2]["key"] != two[1]["key"]
    weights = [zarr_read(Path(two[t]["store"]), "weights") for t in (1, 2)]
    assert not np.array_equal(*weights)
