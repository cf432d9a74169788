"""What decides the keys of train and what reads it, on the tiny generated dataset (plans only, except one cheap run
of the confidences): the profile alone sets the patch size, only the sigma the weighting reads enters the model's key,
and the keys of every stage are the ones the formula without these declarations gives at default sigmas."""
from pathlib import Path

import numpy as np
import pytest

from pipeline.api import Workspace
from pipeline.errors import SetupError
from pipeline.keys import key_of
from stages.app import PIPELINE, SHIPPED_MANIFEST
from tests.tiny import tiny_workspace

FIELDS = "points: 2000\npidx: 80\ntrain: [torus]\ntest: [d20]\nanalytic: []\ntrain_noise: [0.0, 0.05]"
BASE = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 100}, "train": {"epochs": 1}}
READERS = ("train", "predict", "evaluate")
CPU = {**BASE, "train": {**BASE["train"], "profile": "cpu"}, "global_sampling": {"r": 192}, "knn": {"k": 128}}


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Workspace:
    root = tmp_path_factory.mktemp("keys")
    manifest = root / "tiny.yaml"
    fields = "".join(f"    {line}\n" for line in FIELDS.splitlines())
    manifest.write_text("datasets:\n  tiny:\n    kind: generated\n" + fields)
    return Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest], root / "cache")


def _keys(ws: Workspace, params: dict, stages=None) -> dict[str, str]:
    return {str(i.unit): i.key for i in ws.plan(["tiny"], params=params) if stages is None or i.unit.stage in stages}


def _stages_changed(before: dict[str, str], after: dict[str, str]) -> set[str]:
    """The stages of the units whose key differs between two plans' ``_keys``."""
    return {unit.split(":")[0] for unit in before if after[unit] != before[unit]}


def _with(params: dict, stage: str, **values) -> dict:
    return {**params, stage: {**params.get(stage, {}), **values}}


@pytest.mark.parametrize("weighting", ["c_s", "none"])
def test_a_sigma_the_weighting_does_not_read_keeps_the_model_and_its_readers(ws, weighting):
    params = _with(BASE, "train", weighting=weighting)
    before, after = _keys(ws, params), _keys(ws, _with(params, "confidence", sigma_n=0.03))
    readers = [u for u in before if u.split(":")[0] in READERS]
    assert readers and all(before[u] == after[u] for u in readers)
    assert any(before[u] != after[u] for u in before if u.startswith("confidence:"))


@pytest.mark.parametrize(("weighting", "sigma"), [("c_n", "sigma_n"), ("c_s", "sigma_s")])
def test_the_sigma_the_weighting_reads_changes_the_model_and_its_readers(ws, weighting, sigma):
    params = _with(BASE, "train", weighting=weighting)
    before, after = _keys(ws, params, READERS), _keys(ws, _with(params, "confidence", **{sigma: 0.03}), READERS)
    assert before and all(before[u] != after[u] for u in before)


def test_the_profile_alone_sets_the_patch_size_plan_wide(ws):
    plan = ws.plan(["tiny"], params=CPU)
    frames = [i for i in plan if i.unit.stage == "pca_frames"]
    assert {i.unit.member for i in frames} >= {"torus2k", "d202k_noise_white_1.00e-01"}  # training and test shapes
    assert all(i.params.k == 128 and i.derived == {"k": "train.profile=cpu"} for i in frames)
    explicit = _with(CPU, "pca_frames", k=128)
    assert _keys(ws, explicit) == {str(i.unit): i.key for i in plan}  # a -p giving the derived k keeps every key


@pytest.mark.parametrize(("extra", "message"), [
    ({"pca_frames": {"k": 112}}, "-p pca_frames.k=112 conflicts with train.profile=cpu, which needs pca_frames.k=128"),
    ({"global_sampling": {"r": 100}},
     "-p global_sampling.r=100 conflicts with train.profile=cpu, which needs global_sampling.r >= 192"),
    ({"knn": {"k": 100}},
     "-p knn.k=100 conflicts with train.profile=cpu, train.reach=1, which needs knn.k >= 128"),
])
def test_a_setting_the_profile_cannot_read_is_refused_at_plan_time(ws, extra, message):
    params = {**CPU, **{stage: {**CPU.get(stage, {}), **values} for stage, values in extra.items()}}
    with pytest.raises(SetupError) as err:
        ws.plan(["tiny"], params=params)
    assert str(err.value) == message


def test_at_default_sigmas_every_key_is_the_formula_without_keyed_by(ws):
    """Stores cached before train declared keyed_by stay valid: for each weighting at default sigmas every unit's
    provenance names exactly the keys of the stores it loads, so train, predict and evaluate keep their keys."""
    for weighting in ("c_s", "c_n", "none"):
        for item in ws.plan(["tiny"], params=_with(BASE, "train", weighting=weighting)):
            loaded = {alias: {m: k for m, (_, k) in by.items()} for alias, by in item.deps.items()}
            assert item.provenance["deps"] == loaded and item.key == key_of(item.provenance)
            assert set(item.provenance) == {"stage", "version", "params", "shape", "deps", "inputs", "extra"}


def test_a_sigma_decides_only_its_own_confidence(tmp_path):
    """What train's keyed_by declares: c_s does not depend on sigma_n, nor c_n on sigma_s."""
    params = {"queries": {"pool": 100}}
    ws, _ = tiny_workspace(tmp_path, FIELDS, params, only=("confidence",))
    other = {**params, "confidence": {"sigma_s": 0.02, "sigma_n": 0.03}}
    assert ws.run(datasets=["tiny"], params=other, only=["confidence"], scheduler="sync").ok
    for member in ("torus2k", "torus2k_noise_white_5.00e-02"):
        first, second = ws.open("confidence", "tiny", member, params=params), ws.open("confidence", "tiny", member,
                                                                                       params=other)
        for name, sigma, changed in (("c_s", 0.05, 0.02), ("c_n", 0.06, 0.03)):
            match = ws.open("twin_match", "tiny", member, params=params)
            d = match["d_s"] if name == "c_s" else match["d_n"]
            scale = match.attrs["scale_diag"] if name == "c_s" else 1.0
            np.testing.assert_allclose(first[name], np.exp(-d / (scale * sigma)), rtol=1e-5)
            np.testing.assert_allclose(second[name], np.exp(-d / (scale * changed)), rtol=1e-5)


def test_a_plan_of_pca_frames_alone_keeps_the_patch_size_trains_profile_derives(ws):
    """train is outside pca_frames' closure, yet its profile decides pca_frames.k for the whole plan."""
    from stages.training.trainer import patch_points

    alone = ws.plan(["tiny"], only=["pca_frames"], params=CPU)
    full = [i for i in ws.plan(["tiny"], params=CPU) if i.unit.stage == "pca_frames"]
    assert {i.unit.stage for i in alone} == {"source", "queries", "knn", "pca_frames"}
    assert [(i.unit, i.key) for i in alone if i.unit.stage == "pca_frames"] == [(i.unit, i.key) for i in full]
    assert {i.params.k for i in alone if i.unit.stage == "pca_frames"} == {patch_points("cpu")} != {None}


def test_an_epochs_override_scales_the_profiles_learning_rate_milestones():
    from stages.dag.train import TrainParams, scaled_milestones, train_config
    from stages.training.trainer import PROFILES

    assert train_config(TrainParams(profile="cpu")).milestones == PROFILES["cpu"].milestones == (25, 40)
    assert train_config(TrainParams(profile="cpu", epochs=50)).milestones == (25, 40)
    assert train_config(TrainParams(profile="cpu", epochs=12)).milestones == (6, 10)
    assert train_config(TrainParams(profile="paper", epochs=100)).milestones == (50, 75, 100)
    assert scaled_milestones((7,), 10, 1) == (1,)  # never the first epoch


def test_the_qstns_default_start_rotates_and_only_a_set_value_enters_the_key(ws):
    import torch

    from stages.dag.train import TrainParams, label, train_config
    from stages.training.trainer import build_model, config_json

    identity = train_config(TrainParams(profile="cpu"))
    default = train_config(TrainParams(profile="cpu", qstn_start="default"))
    assert "qstn_start" not in config_json(identity) and config_json(default)["qstn_start"] == "default"
    patch = torch.randn(4, 128, 3)
    with torch.no_grad():
        still = build_model(identity).eval().qstn(patch).rotation
        turned = build_model(default).eval().qstn(patch).rotation
    assert torch.allclose(still, torch.eye(3).expand(4, 3, 3), atol=1e-6)
    assert (turned - torch.eye(3)).abs().amax() > 0.05  # PyTorch's init: a rotation away from the PCA frame
    assert label(TrainParams(qstn_start="default")) == "Ours(N) [quick, QSTN default start]"
    unset = _keys(ws, BASE)
    assert _keys(ws, {**BASE, "train": {**BASE["train"], "qstn_start": "identity"}}) == unset
    changed = _keys(ws, {**BASE, "train": {**BASE["train"], "qstn_start": "default"}})
    differs = _stages_changed(unset, changed)
    assert "train" in differs and not differs & {"source", "knn", "global_sampling", "pca_frames", "confidence"}


def test_profile_milestones_keep_the_profiles_steps_and_only_a_set_value_enters_the_key(ws):
    from stages.dag.train import TrainParams, label, train_config

    assert train_config(TrainParams(profile="cpu", epochs=12, milestones="profile")).milestones == (25, 40)
    assert train_config(TrainParams(profile="cpu", epochs=12, milestones="scaled")).milestones == (6, 10)
    assert label(TrainParams(profile="cpu", milestones="profile")) == "Ours(N) [cpu, profile LR steps]"
    unset = _keys(ws, BASE)
    assert _keys(ws, {**BASE, "train": {**BASE.get("train", {}), "milestones": "scaled"}}) == unset
    changed = _keys(ws, {**BASE, "train": {**BASE.get("train", {}), "milestones": "profile"}})
    differs = _stages_changed(unset, changed)
    assert "train" in differs and not differs & {"source", "knn", "global_sampling", "pca_frames", "confidence"}


def test_an_edited_profile_reruns_its_models_and_their_readers_but_nothing_upstream(ws, monkeypatch):
    import dataclasses

    from stages.training import trainer

    before = _keys(ws, BASE)
    quick = trainer.PROFILES["quick"]
    edited = dataclasses.replace(quick, samples_per_shape=quick.samples_per_shape + 1)
    monkeypatch.setitem(trainer.PROFILES, "quick", edited)
    # a new workspace: one remembers each unit's key_extra
    after = _keys(Workspace(PIPELINE, ws.manifest_paths, ws.cache.root), BASE)
    changed = _stages_changed(before, after)
    assert {"train", "predict", "evaluate"} <= changed and not changed & {"source", "knn", "pca_frames", "confidence"}


def _two_datasets(tmp_path) -> Path:
    """tiny (training and test shapes, the default quick profile), paper (the same clouds, its manifest entry
    training under the paper profile: K = 700, R = 1200) and probe (test shapes only)."""
    fields = "".join(f"    {line}\n" for line in FIELDS.splitlines())
    probe = fields.replace("train: [torus]", "train: []")
    manifest = tmp_path / "two.yaml"
    manifest.write_text("datasets:\n  tiny:\n    kind: generated\n" + fields
                        + "  paper:\n    kind: generated\n" + fields + "    params: {train: {profile: paper}}\n"
                        + "  probe:\n    kind: generated\n" + probe)
    return manifest


def test_a_model_trained_under_another_profile_is_refused_by_plan_in_one_line(tmp_path, capsys):
    """tiny's own training fixes its pca_frames at quick's K = 128, while the network trained on ``paper`` (paper
    profile) reads 700-point patches: refused before anything runs, not when predict opens the frames."""
    from stages.app import main

    manifest, cache = _two_datasets(tmp_path), tmp_path / "cache"
    code = main(["plan", "--manifest", str(manifest), "--cache", str(cache), "--dataset", "tiny",
                 "-p", "predict.model=paper"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2
    assert err == ["normals: error: dataset 'paper' train.profile=paper, which needs pca_frames.k=700, conflicts "
                   "with train.profile=quick, which needs pca_frames.k=128"]
    assert not (cache / "stores").exists()


def test_a_test_only_dataset_sizes_its_inputs_by_the_model_it_reads(tmp_path, capsys):
    """probe has no training of its own: its frames and draws follow the paper network it reads, at plan time."""
    import json

    from stages.app import main
    from stages.training.trainer import global_points, patch_points

    manifest = _two_datasets(tmp_path)
    assert main(["plan", "--manifest", str(manifest), "--cache", str(tmp_path / "cache"), "--dataset", "probe",
                 "-p", "predict.model=paper", "--json"]) == 0
    items = [i for i in json.loads(capsys.readouterr().out) if i["dataset"] == "probe"]
    frames = [i for i in items if i["stage"] == "pca_frames"]
    draws = [i for i in items if i["stage"] == "global_sampling"]
    assert frames and {i["params"]["k"] for i in frames} == {patch_points("paper")}
    assert all(i["derived"]["k"] == "dataset 'paper' train.profile=paper" for i in frames)
    assert draws and {i["params"]["keep"] for i in draws} == {global_points("paper")}
    assert all(i["params"]["r"] >= global_points("paper") for i in draws)


def test_a_reaching_patch_needs_its_neighbours_and_only_a_set_value_enters_the_key(ws):
    from stages.dag.train import TrainParams, label, train_config
    from stages.training.trainer import config_json

    assert "patch_reach" not in config_json(train_config(TrainParams(profile="cpu")))["network"]
    assert config_json(train_config(TrainParams(profile="cpu", reach=4)))["network"]["patch_reach"] == 4
    assert label(TrainParams(profile="cpu", reach=4)) == "Ours(N) [cpu, reach 4x]"
    with pytest.raises(SetupError) as err:
        ws.plan(["tiny"], params=_with(BASE, "train", reach=2))
    assert str(err.value) == ("-p knn.k=128 conflicts with train.profile=quick, train.reach=2, which needs "
                              "knn.k >= 256")
    wide = _with(BASE, "knn", k=256)
    unset = _keys(ws, wide)
    assert _keys(ws, _with(wide, "train", reach=1)) == unset
    changed = _keys(ws, _with(wide, "train", reach=2))
    differs = _stages_changed(unset, changed)
    assert {"train", "predict", "evaluate"} <= differs
    assert not differs & {"source", "knn", "global_sampling", "pca_frames", "confidence"}


def test_a_patch_and_global_size_override_sets_what_the_plan_derives_and_only_then_enters_the_key(ws):
    from stages.dag.train import TrainParams, label, train_config

    config = train_config(TrainParams(profile="cpu", patch_points=256, global_points=96))
    assert (config.network.patch_points, config.network.global_points) == (256, 96)
    assert label(TrainParams(profile="cpu", patch_points=256, global_points=96)) == "Ours(N) [cpu, K=256, R=96]"
    wide = _with(_with(BASE, "knn", k=256), "train", patch_points=256, global_points=96)
    plan = ws.plan(["tiny"], params=wide)
    assert {i.params.k for i in plan if i.unit.stage == "pca_frames"} == {256}
    assert {i.params.keep for i in plan if i.unit.stage == "global_sampling"} == {96}
    with pytest.raises(SetupError) as err:
        ws.plan(["tiny"], params=_with(BASE, "train", patch_points=256))
    assert str(err.value) == ("-p knn.k=128 conflicts with train.profile=quick, train.reach=1, "
                              "train.patch_points=256, which needs knn.k >= 256")
    assert _keys(ws, _with(BASE, "train", patch_points=None)) == _keys(ws, BASE)


def test_a_wider_frame_sizes_the_frames_plan_wide_and_only_then_enters_the_key(ws):
    from stages.dag.train import TrainParams, label

    assert label(TrainParams(profile="cpu", frame_points=512)) == "Ours(N) [cpu, frame of 512]"
    wide = _with(_with(BASE, "knn", k=256), "train", frame_points=256)
    plan = ws.plan(["tiny"], params=wide)
    frames = [i for i in plan if i.unit.stage == "pca_frames"]
    assert {i.params.k for i in frames} == {256} and {i.unit.member for i in frames} >= {"torus2k", "d202k"}
    with pytest.raises(SetupError, match="train.frame_points=256, which needs knn.k >= 256"):
        ws.plan(["tiny"], params=_with(BASE, "train", frame_points=256))
    unset, changed = _keys(ws, _with(BASE, "knn", k=256)), _keys(ws, wide)
    differs = _stages_changed(unset, changed)
    assert {"pca_frames", "train", "predict", "evaluate"} <= differs
    assert not differs & {"source", "queries", "knn", "global_sampling", "confidence"}


@pytest.mark.parametrize(("rule", "named"), [("residual", "where noisy"), ("band", "in a band")])
def test_a_frame_rule_enters_the_key_only_when_set_and_needs_a_wider_frame(ws, rule, named):
    from stages.dag.train import TrainParams, label

    assert label(TrainParams(profile="cpu", frame_points=512, frame_rule=rule)) == \
        f"Ours(N) [cpu, frame of 512 {named}]"
    wide = _with(_with(BASE, "knn", k=256), "train", frame_points=256)
    plain, ruled = _keys(ws, wide), _keys(ws, _with(wide, "train", frame_points=256, frame_rule=rule))
    differs = _stages_changed(plain, ruled)
    assert {"train", "predict", "evaluate"} <= differs and not differs & {"source", "knn", "pca_frames"}
    assert _keys(ws, _with(wide, "train", frame_points=256, frame_rule="wide")) == plain
    with pytest.raises(SetupError, match=rf"frame_rule = .{rule}. needs frame_points > K = 128; got frame_points"):
        ws.plan(["tiny"], params=_with(BASE, "train", frame_rule=rule))


def test_the_bands_plane_and_width_enter_the_model_keys_only_when_set_and_only_with_the_band_rule(ws):
    from stages.dag.train import TrainParams, label

    assert label(TrainParams(profile="cpu", frame_points=512, frame_rule="band", band_points=64, band_width=6)) == \
        "Ours(N) [cpu, frame of 512 in a band (6 deviations about the 64 nearest)]"
    band = _with(_with(BASE, "knn", k=256), "train", frame_points=256, frame_rule="band")
    plain = _keys(ws, band)
    assert _keys(ws, _with(band, "train", frame_points=256, frame_rule="band", band_width=4.0)) == plain
    for change in ({"band_points": 64}, {"band_width": 6.0}):
        changed = _keys(ws, _with(band, "train", frame_points=256, frame_rule="band", **change))
        differs = _stages_changed(plain, changed)
        assert {"train", "predict", "evaluate"} <= differs and not differs & {"source", "knn", "pca_frames"}
    for change, match in (({"frame_rule": "wide", "band_points": 64}, r"band_points and band_width need frame_rule = "
                                                                      r".band.; got frame_rule = .wide."),
                          ({"frame_rule": "band", "band_points": 256}, r"band_points must be below frame_points = "
                                                                       r"256; got 256")):
        with pytest.raises(SetupError, match=match):
            ws.plan(["tiny"], params=_with(band, "train", frame_points=256, **change))


def test_the_band_code_version_enters_the_keys_of_band_runs_alone(ws, monkeypatch):
    """A fix that changes only band runs' bytes (``BAND_VERSION``) reruns their models and readers, and keeps the key
    of a wide-frame run and of the paper's patch."""
    from stages.dag import train

    band = _with(_with(BASE, "knn", k=256), "train", frame_points=256, frame_rule="band", band_points=64)
    others = [BASE, _with(_with(BASE, "knn", k=256), "train", frame_points=256)]
    before = [_keys(ws, params) for params in (band, *others)]
    monkeypatch.setattr(train, "BAND_VERSION", train.BAND_VERSION + 1)
    # a new workspace: one remembers each unit's key_extra
    fresh = Workspace(PIPELINE, ws.manifest_paths, ws.cache.root)
    after = [_keys(fresh, params) for params in (band, *others)]
    differs = _stages_changed(before[0], after[0])
    assert {"train", "predict", "evaluate"} <= differs and not differs & {"source", "knn", "pca_frames", "confidence"}
    assert after[1:] == before[1:]


def test_the_band_frame_rule_is_refused_with_a_patch_that_reaches_farther(ws):
    params = _with(_with(BASE, "knn", k=512), "train", frame_points=300, frame_rule="band", reach=2)
    with pytest.raises(SetupError, match=r"frame_rule = .band. needs reach = 1 .*; got reach = 2"):
        ws.plan(["tiny"], params=params)


def test_the_fine_scale_enters_the_model_keys_only_when_set_and_must_fit_inside_the_patch(ws):
    from stages.dag.train import TrainParams, label

    assert label(TrainParams(profile="cpu", fine_points=32)) == "Ours(N) [cpu, fine scale of 32]"
    plain, fine = _keys(ws, CPU), _keys(ws, _with(CPU, "train", fine_points=32))
    differs = _stages_changed(plain, fine)
    assert {"train", "predict", "evaluate"} <= differs
    assert not differs & {"source", "queries", "knn", "global_sampling", "pca_frames", "confidence"}
    assert _keys(ws, _with(CPU, "train", fine_points=None)) == plain
    for value, message in ((128, r"fine_points must lie between the profile's encode_knn = 8 and K = 128; got 128"),
                           (8, r"-p train.fine_points=8: train.fine_points must be >= 16; got 8")):
        with pytest.raises(SetupError, match=message):
            ws.plan(["tiny"], params=_with(CPU, "train", fine_points=value))
    with pytest.raises(SetupError, match=r"fine_points needs reach = 1 \(its points are the patch's nearest\); got "
                                         r"reach = 2"):
        ws.plan(["tiny"], params=_with(_with(CPU, "knn", k=256), "train", fine_points=32, reach=2))


def test_the_frame_prior_enters_the_model_keys_only_when_set(ws):
    from stages.dag.train import TrainParams, label

    assert label(TrainParams(profile="cpu", frame_prior=True)) == "Ours(N) [cpu, correcting its frame's normal]"
    plain = _keys(ws, CPU)
    assert _keys(ws, _with(CPU, "train", frame_prior=False)) == plain
    prior = _keys(ws, _with(CPU, "train", frame_prior=True))
    differs = _stages_changed(plain, prior)
    assert {"train", "predict", "evaluate"} <= differs and not differs & {"source", "knn", "pca_frames", "confidence"}
