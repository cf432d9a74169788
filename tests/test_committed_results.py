"""A committed report that costs more than an hour to rebuild regenerates from the remote of its result stores
committed beside it: its trained model and tables stores are pulled into an empty cache, the report's stated
command then computes nothing and writes the committed files byte for byte.

The network's key holds the CPU kernels torch ran (``cpu_capability``), so each report names the ones it was made
with and the commands run under ``ATEN_CPU_CAPABILITY`` set to them (a CPU with more, e.g. AVX512, runs the AVX2
kernels alike). A remote made by earlier code holds no store for the current keys (a stage's code version or a
dependency changed what decides them); the test then skips, naming the report to retrain and push again (its README
says how)."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.pipeline.helpers import complete_store_dirs

REPO = Path(__file__).resolve().parents[1]


def _params(*settings: str) -> list[str]:
    """``-p`` before each ``stage.param=value`` setting, as the command line takes them."""
    return [word for setting in settings for word in ("-p", setting)]


CPU12 = ("train.profile=cpu", "train.epochs=12")
BAND = ("train.frame_points=512", "train.frame_rule=band", "train.band_points=32", "train.band_width=8")
# folder under reports/, dataset, the -p of its command, the report's other flags, the CPU kernels of its network
COMMITTED = [("synth-cpu12", "synth", _params(*CPU12), ["--maps", "0"], "avx2"),
             ("synth-cpu12/fine_32", "synth", _params(*CPU12, "train.frame_points=512", "train.fine_points=32"),
              ["--maps", "0"], "avx2"),
             ("synth-cpu12/band_32", "synth", _params(*CPU12, *BAND, "train.fine_points=32"), ["--maps", "0"], "avx2")]


def _cpu_has(capability: str) -> bool:
    flags = next((line.split(":", 1)[1].split() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("flags")), []) if Path("/proc/cpuinfo").is_file() else []
    return {"avx2": "avx2", "avx512": "avx512f"}.get(capability) in flags or capability == "default"


def _normals(args: list[str], capability: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "ATEN_CPU_CAPABILITY": capability}
    env.pop("NORMALS_REMOTE", None)
    return subprocess.run([sys.executable, "-m", "stages.command", *args], cwd=REPO, env=env, capture_output=True,
                          text=True)


@pytest.mark.parametrize("folder, dataset, params, flags, capability", COMMITTED, ids=[c[0] for c in COMMITTED])
def test_a_committed_report_regenerates_from_its_remote(folder, dataset, params, flags, capability, tmp_path):
    if not _cpu_has(capability):
        pytest.skip(f"reports/{folder} was made with torch's {capability} kernels, which this CPU lacks")
    committed, remote = REPO / "reports" / folder, REPO / "reports" / folder / "remote"
    cache, out = tmp_path / "cache", tmp_path / "out"
    common = ["--dataset", dataset, *params, "--cache", str(cache)]
    pulled = _normals(["pull", str(remote), *common, "--stage", "train", "--stage", "tables", "--quiet"], capability)
    assert pulled.returncode == 0, pulled.stderr
    if not complete_store_dirs(cache, "tables"):
        pytest.skip(f"reports/{folder}/remote holds no tables store for this code's keys: retrain and push it as "
                    f"reports/{folder}/README.md says")
    report = _normals(["report", *common, *flags, "--out", str(out), "--no-remote"], capability)
    assert report.returncode == 0, report.stderr
    written = sorted(p.name for p in out.iterdir())
    assert written and all((committed / name).is_file() for name in written)
    _assert_same_bytes(out, committed, written)
    _assert_computed_nothing(cache)
    assert len(complete_store_dirs(cache, "tables")) == 1


def _assert_same_bytes(out: Path, committed: Path, names: list[str]) -> None:
    assert {name: (out / name).read_bytes() for name in names} == \
        {name: (committed / name).read_bytes() for name in names}


def _assert_computed_nothing(cache: Path) -> None:
    """Only the pulled stores are in the cache: the command that wrote the files computed no store."""
    assert {p.parent.name for p in (cache / "stores").glob("*/*.zarr")} == {"train", "tables"}


# folder under reports/, dataset, the base -p of its seed study, the seeds, the weightings its experiments train
SEED_STUDIES = [("synth-cpu12/seeds_frame_512", "synth", _params(*CPU12, "train.frame_points=512"),
                 (2022, 2023, 2024), ("c_n", "none", "c_s"), "avx2"),
                ("synth-model-ridged/weighting", "synth-ridged", _params(*CPU12, *BAND, "train.fine_points=16"),
                 (2022,), ("c_n", "none"), "avx2")]


@pytest.mark.parametrize("folder, dataset, params, seeds, weightings, capability", SEED_STUDIES,
                         ids=[s[0] for s in SEED_STUDIES])
def test_a_committed_seed_study_regenerates_from_its_remote(folder, dataset, params, seeds, weightings, capability,
                                                           tmp_path):
    if not _cpu_has(capability):
        pytest.skip(f"reports/{folder} was made with torch's {capability} kernels, which this CPU lacks")
    committed, remote = REPO / "reports" / folder, REPO / "reports" / folder / "remote"
    cache, out = tmp_path / "cache", tmp_path / "out"
    common = ["--dataset", dataset, *params, "--cache", str(cache)]
    for seed in seeds:
        for weighting in weightings:
            pulled = _normals(["pull", str(remote), *common, "-p", f"train.seed={seed}", "-p",
                               f"train.weighting={weighting}", "--stage", "train", "--stage", "tables", "--quiet"],
                              capability)
            assert pulled.returncode == 0, pulled.stderr
    if len(complete_store_dirs(cache, "tables")) != len(seeds) * len(weightings):
        pytest.skip(f"reports/{folder}/remote holds no tables stores for this code's keys: rerun and push the study "
                    f"as reports/{folder}/README.md says")
    report = _normals(["experiments", *common, "--seeds", str(len(seeds)), "--report", "--out", str(out),
                       "--no-remote"], capability)
    assert report.returncode == 0, report.stderr
    written = sorted(p.name for p in out.iterdir())
    assert written == sorted(p.name for p in committed.iterdir() if p.is_file() and p.name != "README.md")
    _assert_same_bytes(out, committed, written)
    _assert_computed_nothing(cache)
