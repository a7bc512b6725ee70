"""``moped bench rotation|zoom|movie|scale|all [--quick] [--json] [--out DIR]``: the paper's benchmarks."""
from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path

from common.detect.config import ConfigError, DetectorConfig, parse_set_options

from .paper import BENCHMARKS, FULL, QUICK, Sizes, progress, select_modes
from .report import machine, write_report

RESULTS = Path(__file__).resolve().parent / "results"


def _clean(value):
    """JSON-safe: NaN becomes null, numpy scalars plain numbers."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if hasattr(value, "item"):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def run(names: list[str], sizes: Sizes, out: Path, as_json: bool = False, quick: bool = False) -> Path:
    """Run the named benchmarks in one process, print each measurement, write REPORT.md and plots."""
    info = machine()
    t0 = time.perf_counter()

    def emit(row: dict) -> None:
        if as_json:
            print(json.dumps(_clean(row)), flush=True)

    results = {}
    for name in names:
        progress(f"== {name}")
        results[name] = BENCHMARKS[name](sizes, emit)
    path = write_report(results, info, out, quick, time.perf_counter() - t0)
    (out / "results.json").write_text(json.dumps(_clean({"machine": info, "results": results}), indent=1))
    progress(f"wrote {path}")
    return path


def scale_sizes(sizes: Sizes, args) -> Sizes:
    """``sizes`` with the scale benchmark's ``--sizes``, ``--modes``, ``--set`` and ``--jobs`` applied."""
    changes = {"jobs": max(1, args.jobs)}
    if args.sizes:
        counts = [int(c) for c in args.sizes.split(",") if c.strip()]
        if not counts or min(counts) < 1:
            raise ValueError(f"--sizes wants model counts such as 100,1000, got '{args.sizes}'")
        changes["scale_db"] = counts
    if args.modes:
        changes["scale_modes"] = [m.strip() for m in args.modes.split(",") if m.strip()]
        select_modes(changes["scale_modes"])  # an unknown name is refused before anything runs
    if args.set and args.benchmark == "scale":
        changes["scale_overrides"] = parse_set_options(args.set)
        DetectorConfig().with_overrides(changes["scale_overrides"])  # refused here when wrong
    return dataclasses.replace(sizes, **changes)


def cmd_bench(args) -> int:
    if args.benchmark == "accuracy":
        from .accuracy import cmd_accuracy
        return cmd_accuracy(args)
    if args.benchmark == "sfm":
        from .sfm import cmd_sfm
        return cmd_sfm(args)
    if args.benchmark == "scaling":
        from .bench_scaling import cmd_scaling
        return cmd_scaling(args)
    if args.benchmark == "fullsize":
        from .bench_fullsize import cmd_fullsize
        return cmd_fullsize(args)
    names = list(BENCHMARKS) if args.benchmark == "all" else [args.benchmark]
    out = Path(args.out) if args.out else RESULTS / ("quick" if args.quick else "")
    try:
        sizes = scale_sizes(QUICK if args.quick else FULL, args)
    except (ValueError, ConfigError) as exc:
        print(f"moped bench: {exc}", file=sys.stderr)
        return 2
    path = run(names, sizes, out, args.json, args.quick)
    if not args.json:
        print(path.read_text())
    return 0


def add_commands(subparsers) -> None:
    p = subparsers.add_parser("bench", help="the paper's benchmarks (Rotation, Zoom, movies, scalability; 'all'), "
                                            "accuracy on unseen objects and views ('accuracy'), models from photos ('sfm'), "
                                            "extraction and matching attached at run time ('scaling'), "
                                            "full-size frames and shared memory through the graph ('fullsize')")
    p.add_argument("benchmark", choices=[*BENCHMARKS, "all", "accuracy", "sfm", "scaling", "fullsize"])
    p.add_argument("--suite", choices=["cards", "objects", "all"], default="all", help="accuracy: which scenes")
    p.add_argument("--seeds", default="held-out",
                   help="accuracy: 'held-out' (1000-1007), 'tuning' (0-7), or e.g. '1000-1015' or '3,5' "
                        "(seeds from 1000 on are held out); sfm: 'held-out' (1000-1001), 'tuning' (0-1), or a list")
    p.add_argument("--scenes", type=int, default=4, help="accuracy: scenes per seed")
    p.add_argument("--jobs", type=int, default=1, help="accuracy: worlds run side by side in this many processes; "
                                                       "scale: card models built this many at a time")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="accuracy, scale: a detector parameter, as for moped detect (e.g. matching.index=ivf-hnsw)")
    p.add_argument("--sizes", help="scale: database sizes in models, e.g. 100,1000 (default 20,50,100,200; "
                                   "10,30 with --quick)")
    p.add_argument("--modes", help="scale: matching modes, e.g. moped-k4,posesec (moped: k = 4, 30 and 90; "
                                   "default every mode)")
    p.add_argument("--quick", action="store_true", help="a small version of each benchmark (minutes)")
    p.add_argument("--json", action="store_true", help="one JSON object per line per measurement")
    p.add_argument("--out", help="folder for REPORT.md, results.json and plots "
                                 "(default bench/results, bench/results/quick with --quick)")
    from .bench_scaling import add_options as scaling_options
    scaling_options(p)
    from .bench_fullsize import add_options as fullsize_options
    fullsize_options(p)
    p.set_defaults(func=cmd_bench)

