"""``train.columns``: a training subset by noise column. Unset it is no part of the key (every store keyed before
it keeps its key); set it changes the model's key and its readers', and the training reads, and so computes, the
stores of the clouds it names only (the tiny generated dataset: one shape, clean and at 0.6%)."""
import pytest

from pipeline.api import Workspace
from pipeline.errors import SetupError
from tests.tiny import tiny_dataset

FIELDS = "points: 2000\npidx: 80\ntrain: [torus]\ntest: [d20]\nanalytic: []\ntrain_noise: [0.0, 0.05]"
BASE = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 100}, "train": {"epochs": 1}}
CLEAN, NOISY = "torus2k", "torus2k_noise_white_5.00e-02"


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Workspace:
    return tiny_dataset(tmp_path_factory.mktemp("subset"), FIELDS)[0]


def _with_columns(columns) -> dict:
    return {**BASE, "train": {**BASE["train"], "columns": columns}}


def _keys(plan) -> dict[str, str]:
    return {str(i.unit): i.key for i in plan}


def test_unset_columns_keep_every_key_and_set_ones_change_the_model_and_its_readers(ws):
    default = _keys(ws.plan(["tiny"], params=BASE))
    assert _keys(ws.plan(["tiny"], params=_with_columns(None))) == default
    train = next(i for i in ws.plan(["tiny"], params=BASE) if i.unit.stage == "train")
    assert "columns" not in train.provenance["params"]
    assert set(train.deps["source"]) == {CLEAN, NOISY}
    clean = _keys(ws.plan(["tiny"], params=_with_columns(["None"])))
    changed = {u for u in default if default[u] != clean.get(u)}
    assert "train:tiny" in changed and any(u.startswith("predict:") for u in changed)
    assert not any(u.split(":")[0] in ("source", "knn", "global_sampling", "pca_frames", "baseline") for u in changed)
    # both columns named: the same clouds as unset, but a set value is keyed as given
    both = _keys(ws.plan(["tiny"], params=_with_columns(["None", "0.6%"])))
    assert both["train:tiny"] not in (default["train:tiny"], clean["train:tiny"])


def test_only_the_named_clouds_are_read_and_computed(ws):
    params = _with_columns(["None"])
    plan = ws.plan(["tiny"], only=["train"], params=params)
    train = next(i for i in plan if i.unit.stage == "train")
    assert all(set(by_member) == {CLEAN} for by_member in train.deps.values())
    assert not [i for i in plan if i.unit.member == NOISY]
    report = ws.run(["tiny"], only=["train"], params=params, scheduler="sync")
    assert report.ok
    assert ws.open("train", "tiny", params=params).attrs["shapes"] == [CLEAN]
    assert ws.open("train", "tiny", params=params).attrs["label"] == "Ours(N) [quick, trained on None]"
    made = {i.unit.member for i in ws.plan(["tiny"], params=params) if i.action == "reuse"}
    assert CLEAN in made and NOISY not in made


def test_columns_naming_no_training_cloud_are_refused_at_plan_time(ws):
    with pytest.raises(SetupError, match=r"train.columns=\['1.2%'\]: dataset 'tiny' has no training cloud"):
        ws.plan(["tiny"], params=_with_columns(["1.2%"]))
    with pytest.raises(SetupError, match="train.columns"):
        ws.plan(["tiny"], params=_with_columns(["2%"]))
