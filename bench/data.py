"""Where the benchmarks find the real MOPED data (beside the clone, never copied in) and put results."""
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT.parent / "shared" / "moped-example"
RESULTS = ROOT / "bench" / "results"


def run_on_real_data(run, *args) -> int:
    """Print ``run(*args)``'s report, or say (exit code 1) that the real data is missing."""
    if not (EXAMPLE / "models").is_dir():
        print(f"bench: the real MOPED data is not at {EXAMPLE}; nothing to measure", file=sys.stderr)
        return 1
    print(run(*args))
    return 0
