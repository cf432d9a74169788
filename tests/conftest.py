"""Shared fixtures: where the read-only benchmark files live, and skipping cleanly without them."""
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
