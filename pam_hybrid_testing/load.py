"""CPU-burning processes beside a test: a busy machine, on purpose (as benchmarks/burn.py)."""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Iterator
from contextlib import contextmanager

# A burner stops by itself after this long [s] even if its parent dies without stopping it.
BURN_LIMIT = 600.0


def burn(deadline: float) -> None:
    """Spin on arithmetic until time.monotonic() reaches ``deadline``."""
    x = 0.0
    while time.monotonic() < deadline:
        for _ in range(100_000):
            x = x * 1.0000001 + 1.0
        x = 0.0


@contextmanager
def cpu_burners(count: int = 3) -> Iterator[list[mp.Process]]:
    """``count`` processes spinning on arithmetic at normal priority while the block runs;
    terminated and joined on leaving."""
    deadline = time.monotonic() + BURN_LIMIT
    burners = [mp.get_context("spawn").Process(target=burn, args=(deadline,), daemon=True)
               for _ in range(count)]
    for burner in burners:
        burner.start()
    try:
        yield burners
    finally:
        for burner in burners:
            burner.terminate()
        for burner in burners:
            burner.join(10.0)
