"""The ``normals`` entry point: a Ctrl-C while the application is still importing ends with one line and 130."""
import signal
import subprocess
import sys
import time

import pytest


@pytest.mark.parametrize("delay_s", [0.1, 0.6])
def test_a_signal_during_start_up_is_one_line_and_exit_130(tmp_path, delay_s):
    # The delay counts from the interpreter's own start-up (site, which may compile a fresh venv's files for seconds
    # on a busy machine): a signal before it is Python's, not the application's.
    code = ("import runpy, sys\n"
            f"sys.argv = ['normals', 'plan', '--cache', {str(tmp_path / 'cache')!r}]\n"
            "print('ready', file=sys.stderr, flush=True)\n"
            "runpy.run_module('stages.command', run_name='__main__')\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr.readline() == "ready\n"
    time.sleep(delay_s)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip(f"the plan finished within {delay_s} s, before the signal")
    assert proc.returncode == 130, err
    # one line: the entry point's, or the hard exit's where an import swallowed the signal and went on past 1.5 s
    lines = err.strip().splitlines()
    assert len(lines) == 1 and (lines[0] == "normals: interrupted" or lines[0].endswith(": exiting now")), err


def test_a_signal_after_the_command_is_done_exits_with_the_commands_own_status():
    """Once the command returned, a signal during the interpreter's shutdown ends the process with the command's
    status (here 3), neither by SIGINT (-2) nor with 130: its work and output are complete."""
    code = ("import os, signal, sys, time\n"
            "import stages.app, stages.command\n"
            "stages.app.main = lambda: (print('done'), 3)[1]\n"
            "status = stages.command.main()\n"
            "os.kill(os.getpid(), signal.SIGINT)\n"
            "time.sleep(5)\n"
            "sys.exit(99)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3 and proc.stdout == "done\n", proc.stderr
