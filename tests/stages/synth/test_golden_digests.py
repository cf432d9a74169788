"""Generated clouds are byte-identical to those of the locked library versions, one shape per construction kind; and
the source key follows the generator's identity, so a store made under other library versions is never reused."""
import hashlib
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import stages.synth as synth
from pipeline.api import Workspace
from stages.app import PIPELINE, SHIPPED_MANIFEST
from stages.synth.generate import generate_cloud

LOCK = Path(__file__).resolve().parents[3] / "requirements.lock"

# sha256 of points, normals and pidx bytes of generate_cloud(shape, f"{shape}3k", n=3000, seed=0, pidx_count=100),
# made with requirements.lock's versions (manifold3d 3.5.5, trimesh 5.2.5, numpy 2.4.6).
GOLDEN = {
    "can": "976f937d71499b70a1a944b16e089abf9abc2d14c7dbb914fbe3415d9e845a15",  # primitive: a cylinder, refined
    "star_prism_sharp": "f6ae6ac1ccd8901ff7d93a43f2a40ee74f3e47b96166f2aac1c9ba283fbe3b59",  # extrusion of a polygon
    "torus": "1fab5a438058cf55be15e65818bc157a8cfff392d01c982df9f5a793e79b01b2",  # revolution of a circle
    "block_steps": "eef52716b3c1dc901de4f7644b5945edf9a822974fbcacb9c7d14943de150d59",  # boolean union of two boxes
    "sphere_analytic": "635631c3fade8bff6674cf169ba7d8230662d2a7a328f8c5416c3fba0e0ededc",  # analytic: numpy alone
}


def _locked_versions() -> dict[str, str]:
    pins = (re.fullmatch(r"([A-Za-z0-9_.-]+)==(\S+)", line.strip()) for line in LOCK.read_text().splitlines())
    return {m[1].lower().replace("_", "-"): m[2] for m in pins if m}


def _digest(cloud: dict[str, np.ndarray]) -> str:
    sha = hashlib.sha256()
    for name, dtype in (("points", "<f4"), ("normals", "<f4"), ("pidx", "<i4")):
        sha.update(np.ascontiguousarray(cloud[name], dtype=dtype).tobytes())
    return sha.hexdigest()


def test_lock_pins_every_geometry_library():
    locked = _locked_versions()
    assert all(name in locked for name in synth.GEOMETRY_LIBRARIES), sorted(locked)
    assert "rtree" in locked and "torch" not in locked  # trimesh's ray queries; torch is installed before the lock


@pytest.mark.parametrize("shape", list(GOLDEN))
def test_cloud_matches_its_golden_digest(shape):
    cloud = generate_cloud(shape, f"{shape}3k", n=3000, seed=0, pidx_count=100)
    locked = _locked_versions()
    versions = ", ".join(f"{name} {synth.metadata.version(name)} (lock {locked.get(name, 'unpinned')})"
                         for name in synth.GEOMETRY_LIBRARIES)
    assert _digest(cloud) == GOLDEN[shape], (
        f"{shape}: generated cloud differs from the golden one; installed {versions}. Install from "
        f"requirements.lock, or, if the change is meant, bump GENERATOR_VERSION and remake the digests and reports")


def _source_keys(tmp_path: Path) -> dict[str, str]:
    manifest = tmp_path / "tiny.yaml"
    manifest.write_text("datasets:\n  tiny:\n    kind: generated\n    points: 500\n    pidx: 50\n"
                        "    train: [torus]\n    test: [can]\n    analytic: []\n")
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest], tmp_path / "cache")
    return {item.unit.member: item.key for item in ws.plan(["tiny"], only=["source"])}


def test_identity_names_the_installed_versions():
    identity = synth.generator_identity()
    assert identity["version"] == synth.GENERATOR_VERSION
    assert {name: identity[name] for name in synth.GEOMETRY_LIBRARIES} == {
        name: synth.metadata.version(name) for name in synth.GEOMETRY_LIBRARIES}


@pytest.mark.parametrize("library", synth.GEOMETRY_LIBRARIES)
def test_source_key_changes_with_a_library_version(tmp_path, monkeypatch, library):
    before = _source_keys(tmp_path)
    installed = synth.metadata.version

    def version(name: str) -> str:
        return "0.0.0.other" if name == library else installed(name)

    monkeypatch.setattr(synth, "metadata", SimpleNamespace(version=version))
    after = _source_keys(tmp_path)
    assert before.keys() == after.keys() and len(before) >= 2
    assert all(before[shape] != after[shape] for shape in before)


def test_source_key_changes_with_the_generator_version(tmp_path, monkeypatch):
    before = _source_keys(tmp_path)
    monkeypatch.setattr(synth, "GENERATOR_VERSION", synth.GENERATOR_VERSION + 1)
    after = _source_keys(tmp_path)
    assert all(before[shape] != after[shape] for shape in before)
