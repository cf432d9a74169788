"""The ``normals`` entry point: a Ctrl-C while the application is still importing ends with one line and 130."""
import signal
import subprocess
import sys
import time

import pytest


@pytest.mark.parametrize("delay_s", [0.1, 0.6])
def test_a_signal_during_start_up_is_one_line_and_exit_130(tmp_path, delay_s):
    proc = subprocess.Popen([sys.executable, "-m", "stages.command", "plan", "--cache", str(tmp_path / "cache")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(delay_s)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip(f"the plan finished within {delay_s} s, before the signal")
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["normals: interrupted"]
