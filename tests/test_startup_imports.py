"""A command's start-up pays for no library only some commands' work needs: ``import stages.app`` (what every
``normals`` command imports before parsing its arguments) loads neither torch nor dask nor matplotlib; the modules
that compute with them import them inside the functions that do."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "dask", "matplotlib")


def test_importing_the_app_loads_no_torch_dask_or_matplotlib():
    code = f"import sys, stages.app; print(sorted(set({HEAVY!r}) & {{m.split('.')[0] for m in sys.modules}}))"
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
