"""Child-process side of the history crash test: saves as the service does, until killed.

Run with ``tests`` on ``PYTHONPATH``. ``forkserver PATH``: print ``ready``; for each
``run N`` line on stdin fork a worker that prints ``pid P`` and then, for N, N+1, ..., saves
``make_calibration(K)`` to PATH and appends it to the history (as the service's save does:
the file, then its history line), printing ``saved K`` after both; when the worker has ended
print ``exited P STATUS``.
"""

from __future__ import annotations

import itertools
import os
import sys
from pathlib import Path

from support.calibration import make_calibration
from tracker_homing.io.calibration_store import append_history, save_calibration


def forkserver(path: Path) -> int:
    print("ready", flush=True)
    for line in sys.stdin:
        command, _, arg = line.strip().partition(" ")
        if command != "run":
            continue
        sys.stdout.flush()
        pid = os.fork()
        if pid == 0:  # the worker: save until killed
            try:
                os.write(1, f"pid {os.getpid()}\n".encode())
                for n in itertools.count(int(arg)):
                    calibration = make_calibration(n)
                    save_calibration(path, calibration)
                    append_history(path, calibration, "zero", float(n))
                    os.write(1, f"saved {n}\n".encode())
            finally:
                os._exit(3)
        _, status = os.waitpid(pid, 0)
        print(f"exited {pid} {status}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(forkserver(Path(sys.argv[2])))
