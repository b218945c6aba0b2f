"""``cli.run_main``'s SIGTERM handling, in a child process so the signals reach nothing else.

torchrun sends SIGTERM to every surviving rank once one has died, and the survivor is by then
usually reporting its own error ("lost rank 1"). That SIGTERM used to raise a second exception
out of the report: a traceback instead of the one line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

SCRIPT = """
import os, signal, sys, time
from ocdrive_agents import cli
from ocdrive_env.errors import OCDriveError

class Lost(OCDriveError):
    def __str__(self):                      # a SIGTERM while the error is being reported
        os.kill(os.getpid(), signal.SIGTERM)
        return "lost rank 1"

def fails(args):
    raise Lost()

def sleeps(args):
    os.kill(os.getpid(), signal.SIGTERM)    # a SIGTERM while the command runs
    time.sleep(30)

which = sys.argv[1]
rc = cli.run_main(cli.Parser(), [], fails if which == "report" else sleeps, interrupted=lambda a: "stopped; kept all")
print("rc", rc, "handler restored", signal.getsignal(signal.SIGTERM) is signal.SIG_DFL)
"""


def run(tmp_path, which):
    script = tmp_path / "term.py"
    script.write_text(SCRIPT)
    return subprocess.run([sys.executable, str(script), which], cwd=REPO, capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(REPO)})


def test_a_sigterm_while_an_error_is_reported_leaves_the_one_line(tmp_path):
    done = run(tmp_path, "report")
    assert done.stderr.strip() == "error: lost rank 1", done.stderr
    assert done.stdout.strip() == "rc 1 handler restored True"


def test_a_sigterm_while_a_command_runs_is_a_ctrl_c(tmp_path):
    done = run(tmp_path, "run")
    assert done.stderr.strip() == "stopped; kept all", done.stderr
    assert done.stdout.strip() == "rc 130 handler restored True"
