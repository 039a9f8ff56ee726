"""A test run started with SIGINT ignored (a background job of a shell without job
control) still starts tools and nodes that hear Ctrl-C (ros_harness.hear_interrupts)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# A run's process: SIGINT ignored, as the shell left it; then what its child inherits.
RUN = """
import signal, subprocess, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)
{prepare}
child = "import signal; print(signal.getsignal(signal.SIGINT) is signal.default_int_handler)"
print(subprocess.run([sys.executable, "-c", child], capture_output=True, text=True,
                     check=True).stdout.strip())
"""


def _child_hears_sigint(prepare: str) -> bool:
    out = subprocess.run([sys.executable, "-c", RUN.format(prepare=prepare)], cwd=REPO,
                         capture_output=True, text=True, check=True, timeout=120)
    return out.stdout.strip().splitlines()[-1] == "True"


def test_a_child_of_a_run_started_with_sigint_ignored_hears_sigint_again() -> None:
    assert not _child_hears_sigint("")  # the trap: ignored across exec
    assert _child_hears_sigint(
        "from pam_hybrid_testing.ros_harness import hear_interrupts; hear_interrupts()")
