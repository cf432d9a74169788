"""A committed report that costs more than an hour to rebuild regenerates from the remote of its result stores
committed beside it: its trained model and tables stores are pulled into an empty cache, the report's stated
command then computes nothing and writes the committed files byte for byte.

A remote made by earlier code holds no store for the current keys (a stage's code version or a dependency changed
what decides them); the test then skips, naming the report to retrain and push again (its README says how)."""
from pathlib import Path

import pytest

from pipeline.api import Workspace
from pipeline.cli import parse_overrides
from pipeline.remote import Remote
from stages.app import PIPELINE, SHIPPED_MANIFEST, main
from tests.pipeline.helpers import complete_store_dirs

REPO = Path(__file__).resolve().parents[1]
# folder under reports/, dataset, the -p of its command, the report's other flags
COMMITTED = [("synth-cpu12", "synth", ["-p", "train.profile=cpu", "-p", "train.epochs=12"], ["--maps", "0"])]


@pytest.mark.parametrize("folder, dataset, params, flags", COMMITTED, ids=[c[0] for c in COMMITTED])
def test_a_committed_report_regenerates_from_its_remote(folder, dataset, params, flags, tmp_path, monkeypatch):
    monkeypatch.delenv("NORMALS_REMOTE", raising=False)
    committed, remote = REPO / "reports" / folder, REPO / "reports" / folder / "remote"
    cache, out = tmp_path / "cache", tmp_path / "out"
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST], cache, remote=False)
    plan = ws.plan([dataset], only=["tables"], params=parse_overrides(params[1::2]), lazy=False)
    tables = next(i for i in plan if i.unit.stage == "tables")
    if not Remote(remote).has("tables", tables.key):
        pytest.skip(f"reports/{folder}/remote holds no tables store for this code's keys (tables {tables.key[:12]}): "
                    f"retrain and push it as reports/{folder}/README.md says")
    common = ["--dataset", dataset, *params, "--cache", str(cache)]
    assert main(["pull", str(remote), *common, "--stage", "train", "--stage", "tables", "--quiet"]) == 0
    assert main(["report", *common, *flags, "--out", str(out), "--no-remote"]) == 0
    written = sorted(p.name for p in out.iterdir())
    assert written and all((committed / name).is_file() for name in written)
    assert {name: (out / name).read_bytes() for name in written} == \
        {name: (committed / name).read_bytes() for name in written}
    computed = {p.parent.name for p in (cache / "stores").glob("*/*.zarr")}
    assert computed == {"train", "tables"}  # the report computed nothing
    assert len(complete_store_dirs(cache, "tables")) == 1
