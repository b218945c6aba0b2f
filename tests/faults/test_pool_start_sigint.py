"""A Ctrl-C that arrives while a pool's workers are starting is not lost: it reaches the parent
as soon as the pool is up (it was held back, not ignored), and the workers never see it."""

import subprocess
import sys

import pytest


def _in_a_process_of_its_own(code: str) -> str:
    """Run ``code`` in a fresh interpreter: the SIGINT it sends itself must not reach the test
    runner (under pytest-xdist a process-directed SIGINT that the main thread blocks goes to one
    of the worker's own threads, and a late one stops the whole worker)."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip()


HELD = """
import os, signal
from ocdrive_agents import workers
reached = False
try:
    with workers.sigint_held():
        os.kill(os.getpid(), signal.SIGINT)          # a Ctrl-C inside the window
        reached = True                                # ... is held back here
    print("not delivered")
except KeyboardInterrupt:
    print("delivered after", reached)
"""


def test_a_sigint_while_workers_start_is_delivered_afterwards():
    assert _in_a_process_of_its_own(HELD) == "delivered after True"


OTHER_THREAD = """
import os, signal, threading, time
from ocdrive_agents import workers
done = threading.Event()
other = threading.Thread(target=done.wait, daemon=True)
other.start()
reached = False
try:
    with workers.sigint_held():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.3)                               # long enough for the other thread to take it
        reached = True
    print("not delivered")
except KeyboardInterrupt:
    print("delivered after", reached, signal.getsignal(signal.SIGINT) is signal.default_int_handler)
finally:
    done.set()
    other.join()
"""


def test_a_sigint_that_another_thread_receives_is_held_too():
    """With the main thread blocking SIGINT the kernel hands a process-directed one to another
    thread (a progress bar's monitor); Python would run its handler in the main thread at once.
    It is held to the end of the window, and the handler is put back."""
    assert _in_a_process_of_its_own(OTHER_THREAD) == "delivered after True True"


CHILD = """
import os, signal, sys, time
from ocdrive_agents.workers import start_pool
pool = start_pool(1)
pid = pool.pids[0]
time.sleep(1.0)
blocked = int(open(f"/proc/{pid}/status").read().split("SigBlk:")[1].split()[0], 16)
ignored = int(open(f"/proc/{pid}/status").read().split("SigIgn:")[1].split()[0], 16)
print(bool(blocked & (1 << (signal.SIGINT - 1))), bool(ignored & (1 << (signal.SIGINT - 1))))
pool.terminate()
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_end_up_ignoring_sigint_unblocked():
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["False", "True"]         # not blocked any more, ignored for good
