"""``torch_build`` (the torch part of train, predict and neural_field keys) without importing torch at plan time: the
answer memoised per fingerprint under $XDG_CACHE_HOME/normals gives the keys a probe gives, a second plan in a fresh
process reads it instead of importing torch, and a changed input of the probe (ATEN_CPU_CAPABILITY) probes afresh."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from stages.training import threads
from stages.training.threads import torch_build

ROOT = Path(__file__).resolve().parents[3]
FIELDS = "points: 2000\npidx: 80\ntrain: [torus]\ntest: [d20]\nanalytic: []\ntrain_noise: [0.0]"
PARAMS = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 100}, "train": {"epochs": 1},
          "orient": {"methods": ["mst", "neural_gf"]}}
# A plan in a fresh process: the torch stages' keys, what torch_build says, and whether torch got imported.
PLAN = f"""
import json, sys
from pipeline.api import Workspace
from stages.app import PIPELINE, SHIPPED_MANIFEST
from stages.training.threads import torch_build
ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, sys.argv[1]], sys.argv[2])
keys = {{str(i.unit): i.key for i in ws.plan(["tiny"], params={PARAMS!r})
        if i.unit.stage in ("train", "predict", "neural_field", "orient")}}
print(json.dumps({{"torch": "torch" in sys.modules, "keys": keys, "build": torch_build(True)}}))
"""


def _plan(root: Path, **env: str) -> dict:
    inherited = {k: v for k, v in os.environ.items() if k != "ATEN_CPU_CAPABILITY"}
    environment = {**inherited, "XDG_CACHE_HOME": str(root / "xdg"), "OMP_NUM_THREADS": "1", **env}
    done = subprocess.run([sys.executable, "-c", PLAN, str(root / "tiny.yaml"), str(root / "cache")], cwd=ROOT,
                          env=environment, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture
def root(tmp_path: Path) -> Path:
    fields = "".join(f"    {line}\n" for line in FIELDS.splitlines())
    (tmp_path / "tiny.yaml").write_text("datasets:\n  tiny:\n    kind: generated\n" + fields)
    return tmp_path


def test_a_second_plan_reads_the_memo_and_a_changed_input_probes_again(root):
    first = _plan(root)
    assert first["torch"]  # nothing memoised yet: torch is asked
    memos = sorted((root / "xdg" / "normals").glob("torch-build-*.json"))
    assert len(memos) == 2  # one for the CPU-only build (predict), one with the device (train, neural_field)
    assert {k.split(":")[0] for k in first["keys"]} == {"train", "predict", "neural_field", "orient"}

    second = _plan(root)
    assert not second["torch"]
    assert second["keys"] == first["keys"] and second["build"] == first["build"]

    lowered = _plan(root, ATEN_CPU_CAPABILITY="default")
    assert lowered["torch"]  # another fingerprint: a fresh probe, not the memo
    assert lowered["build"]["cpu_capability"] == "DEFAULT"
    assert len(list((root / "xdg" / "normals").glob("torch-build-*.json"))) == 4
    changed = first["build"]["cpu_capability"] != "DEFAULT"
    assert all((lowered["keys"][unit] != key) == changed for unit, key in first["keys"].items())


@pytest.mark.parametrize("damage", ["torn", "wrong build"])
def test_the_memo_holds_exactly_what_torch_says_and_a_damaged_one_is_replaced(tmp_path, monkeypatch, damage):
    import torch

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(threads, "_BUILDS", {})
    expected = {"torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability()}
    assert torch_build(False) == expected
    [path] = (tmp_path / "normals").glob("torch-build-*.json")
    memo = json.loads(path.read_text())
    assert memo["build"] == expected and memo["fingerprint"] == threads._fingerprint(False)
    # torch is loaded here, so its own answer wins over a memo that disagrees, and mends it
    path.write_text(path.read_text()[:40] if damage == "torn" else
                    json.dumps({**memo, "build": {"torch": "0.0", "cpu_capability": "X"}}))
    monkeypatch.setattr(threads, "_BUILDS", {})
    assert torch_build(False) == expected
    assert json.loads(path.read_text())["build"] == expected


def test_the_fingerprint_follows_the_inputs_torch_reads(monkeypatch):
    monkeypatch.delenv("ATEN_CPU_CAPABILITY", raising=False)
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    cpu, cuda = threads._fingerprint(False), threads._fingerprint(True)
    assert cpu is not None and cuda is not None and "gpu" in cuda and "gpu" not in cpu
    assert any(name.endswith("libtorch_cpu.so") for name in cpu["files"])
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "1")
    assert threads._fingerprint(False) == cpu and threads._fingerprint(True) != cuda
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "default")
    assert threads._fingerprint(False) != cpu
