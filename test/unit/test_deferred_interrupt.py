"""pam_hybrid_control.tools.client.DeferredInterrupt: Ctrl-C at the client's own steps."""

from __future__ import annotations

import os
import signal

import pytest

from pam_hybrid_control.tools.client import DeferredInterrupt


def test_a_sigint_is_raised_at_the_next_check_once_and_not_where_it_landed() -> None:
    before = signal.getsignal(signal.SIGINT)
    with DeferredInterrupt() as interrupt:
        interrupt.check()  # nothing pending
        os.kill(os.getpid(), signal.SIGINT)  # delivered here: must not raise here
        total = sum(range(1000))  # bytecode on which Python would have raised it
        assert interrupt.pending and total == 499500
        with pytest.raises(KeyboardInterrupt):
            interrupt.check()
        interrupt.check()  # once per Ctrl-C
    assert signal.getsignal(signal.SIGINT) is before
