#!/usr/bin/env python3
"""Run a command beside CPU-burning processes: a busy user's machine, on purpose.

    python benchmarks/burn.py                 # 3 burners until Ctrl-C
    python benchmarks/burn.py -n 3 -- make test
    python benchmarks/burn.py -n 3 --seconds 600

Each burner is a process spinning on arithmetic at normal priority (so the
scheduler shares the cores with the command, as on a busy laptop). With a
command, the burners start first, the command runs, the burners stop, and the
command's exit status is returned; they also stop on SIGINT/SIGTERM and after
``--seconds`` (a safety bound, default one hour).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

# pam_hybrid_testing is not installed: the repository root on the path.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from pam_hybrid_testing.load import burn  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-n", "--burners", type=int, default=3, help="processes (default 3)")
    parser.add_argument("--seconds", type=float, default=3600.0,
                        help="stop the burners after this long at the latest (default 3600)")
    parser.add_argument("command", nargs=argparse.REMAINDER,
                        help="command to run beside the burners (after --)")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if args.burners < 0 or args.seconds <= 0:
        parser.error("--burners must be >= 0 and --seconds > 0")
    deadline = time.monotonic() + args.seconds
    burners = [mp.Process(target=burn, args=(deadline,), daemon=True)
               for _ in range(args.burners)]
    for burner in burners:
        burner.start()
    print(f"burn: {args.burners} CPU burners on {os.cpu_count()} cores "
          f"(pids {', '.join(str(b.pid) for b in burners)})", file=sys.stderr, flush=True)

    def stop(*_: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    status = 0
    try:
        if command:
            status = subprocess.call(command)
        else:
            while time.monotonic() < deadline:
                time.sleep(1.0)
    except KeyboardInterrupt:
        status = 130
    finally:
        for burner in burners:
            burner.terminate()
        for burner in burners:
            burner.join(5.0)
        print("burn: burners stopped", file=sys.stderr, flush=True)
    return status


if __name__ == "__main__":
    sys.exit(main())
