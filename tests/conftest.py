"""Shared fixtures: where the read-only benchmark files live (skipping cleanly without them), and no stray project
datasets file, no writes to the user's own cache folder."""
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder ../shared/data beside the checkout; tests that need it skip when a fresh clone has none."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"{SHARED_DATA} is absent (a fresh clone has no shared benchmark files)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def pcpnet_dir(shared_data: Path) -> Path:
    path = shared_data / "pcpnet"
    if not (path / "armadillo100k.xyz").is_file():
        pytest.skip(f"{path} has no armadillo100k files")
    return path


@pytest.fixture(scope="session", autouse=True)
def _no_project_datasets_file(tmp_path_factory):
    """Point $NORMALS_DATASETS at a file that does not exist, so that a ./normals_datasets.yaml left in the checkout
    by `normals add-meshes` never joins the tests' manifests (a test of that file sets its own)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("NORMALS_DATASETS", str(tmp_path_factory.mktemp("project") / "normals_datasets.yaml"))
        yield


@pytest.fixture(scope="session", autouse=True)
def _private_user_cache(tmp_path_factory):
    """Point $XDG_CACHE_HOME at a folder of the test session, so the torch-build memo (stages/training/threads.py)
    that plans write is never the user's own."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("user-cache")))
        yield
