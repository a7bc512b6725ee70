"""What the benchmarks share: where the real MOPED data is (beside the clone, never copied in), where
results go, progress lines and plotting."""
import signal
import subprocess
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT.parent / "shared" / "moped-example"
RESULTS = ROOT / "bench" / "results"
SUFFIX_ENCODING = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png"}  # a Frame's encoding of an image file


def run_on_real_data(run, *args) -> int:
    """Print ``run(*args)``'s report, or say (exit code 1) that the real data is missing."""
    if not (EXAMPLE / "models").is_dir():
        print(f"bench: the real MOPED data is not at {EXAMPLE}; nothing to measure", file=sys.stderr)
        return 1
    print(run(*args))
    return 0


def progress(text: str) -> None:
    print(f"[bench] {text}", file=sys.stderr, flush=True)


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend, or None (said on stderr) when it is not installed."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        progress("matplotlib not installed: no plot (pip install -e '.[bench]')")
        return None
    return plt


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGTERM, grace: float = 15.0) -> None:
    """Send ``sig`` to a process still running, SIGKILL it after ``grace`` seconds, and reap it."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class LaunchStderr:
    """A launched graph's stderr, read on a thread of its own: its lines, the endpoint once it listens, and
    ``ready`` once an external-source graph says every stage is up."""

    def __init__(self, stream):
        self.lines: list[str] = []
        self.endpoint = None
        self.ready = threading.Event()
        self.closed = threading.Event()  # set at the end of the stream (every process that wrote to it is gone)
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream):
        for line in stream:
            self.lines.append(line.rstrip("\n"))
            if "graph listening on " in line:
                self.endpoint = line.split("graph listening on ")[1].split()[0]
            if "graph ready" in line:
                self.ready.set()
        self.closed.set()

    def tail(self, n: int = 5) -> str:
        return " | ".join(self.lines[-n:])
