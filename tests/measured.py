"""Run a command to its end under an address-space limit and measure its peak resident memory.

``os.wait4`` on a child forked from the test process reports at least the *test process's* size: a forked
child starts with its parent's resident pages, and Linux keeps that high-water mark across ``exec``. So the
command is started from a small middle process (a fresh interpreter), whose own child's peak is the
command's alone (with the children it waited for).
"""
from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

_MIDDLE = """
import os, resource, subprocess, sys, threading
limit, timeout, report = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
proc = subprocess.Popen(sys.argv[4:])
timer = threading.Timer(timeout, proc.kill)
timer.start()
_, status, usage = os.wait4(proc.pid, 0)
timer.cancel()
code = os.waitstatus_to_exitcode(status)
open(report, "w").write(f"{code} {usage.ru_maxrss}")
"""


def run_measured(argv: list[str], memory_limit: int, timeout: float = 120, cwd: str | Path | None = None,
                 stdin=subprocess.DEVNULL) -> tuple[int, str, str, int]:
    """Exit status, stdout, stderr and peak resident bytes of ``argv`` run under ``memory_limit`` bytes of
    address space, killed after ``timeout`` seconds (exit status -9)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report"
        with open(Path(tmp) / "out", "w+") as out, open(Path(tmp) / "err", "w+") as err:
            subprocess.run([sys.executable, "-c", _MIDDLE, str(memory_limit), str(timeout), str(report),
                            *map(str, argv)], cwd=cwd, stdout=out, stderr=err, stdin=stdin, check=True,
                           timeout=timeout + 30)
            out.seek(0)
            err.seek(0)
            code, peak_kib = report.read_text().split()
            return int(code), out.read(), err.read(), int(peak_kib) << 10
