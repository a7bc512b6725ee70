"""Throughput with extraction and matching processes attached at run time, against the CPU bound, in one graph.

    moped bench scaling [--frames 36] [--warmup 10] [--rounds 2] [--window 8] [--data auto|real|demo] [--quiet S]
    python -m bench.bench_scaling ...

Launches ``moped launch --source external`` once (the shipped dataflow.yaml: one extraction, one matching
process) on the real MOPED frames and models (``../shared/moped-example``; else the embedded demo's cards)
and publishes the frames in turn on ``input/frames`` from this process, keeping ``--window`` frames unfinished
(the source holds its queue_size of 4 in flight, the rest wait at its door), so the graph never waits for
input. Four configurations follow one another in that one graph, each changed at run time with ``moped
worker``:

    a. as launched: 1 extraction, 1 matching
    b. + an attached extraction process (``moped worker --stage extraction --id ex2``): 2 extraction, 1 matching
    c. + an attached matching process (``--stage matching --id ma2``): 2 and 2
    d. the attached extraction process leaves (Ctrl-C): 1 extraction, 2 matching

(a->b is the second extraction process, b->c the second matching one with two extractors, a->d the second
matching one with one extractor.) ``--rounds`` runs a b c d again (the attached matching process leaving
first, fresh ids), and the rounds of a configuration are pooled, so that other work on a shared machine
weighs less; the benchmark first waits up to ``--quiet`` seconds for that work to calm down. After each change ``--warmup`` results are let by, then ``--frames`` results
are timed: frames per second = frames / (the last's arrival - the warm-up's last's). ``by`` of each result
(Detections) shows which process extracted and matched it: the attached ones must have had work.

The CPU bound: the CPU time (utime + stime, /proc/PID/stat) of every graph process (the launcher with its
zenoh router, its stage processes, the attached ones) over the timed frames, divided by the frames, is the CPU
seconds per frame; the bound is cores (sched_getaffinity) / that. Each configuration's frames per second is
given as a share of its bound, with the cores the graph kept busy, the CPU per stage, and each step's time
inside its stage (the results' timings_ms: a single-threaded process of a step can do at most
processes x 1000 / busy ms frames per second). Writes bench/results/scaling.md, scaling.json, scaling.png.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from bench.data import EXAMPLE, RESULTS, ROOT, SUFFIX_ENCODING, LaunchStderr, progress, pyplot, stop_process
from common.wire.messages import Detections, EndOfStream, Frame, FrameDropped, MessageError, decode, encode
from common.wire.topics import Topics
from launcher.demo import ensure_demo
from stages.node import graph_info, session_config

LAUNCHER = "launcher (router)"
TICK = os.sysconf("SC_CLK_TCK")
# step (timings_ms key) -> the stage whose processes run it
STEP_STAGE = {"extract": "extraction", "match": "matching", "cluster": "clustering", "coarse": "coarse",
              "merge": "merging", "fine": "fine", "filter": "filtering"}
# (label, extraction processes, matching processes, the change made before it: attach/leave, stage, process)
CONFIGS = [("a. as launched", 1, 1, None),
           ("b. + attached extraction", 2, 1, ("attach", "extraction", "ex2")),
           ("c. + attached matching", 2, 2, ("attach", "matching", "ma2")),
           ("d. attached extraction left", 1, 2, ("leave", "extraction", "ex2"))]


def schedule(rounds: int) -> list[tuple[int, str, int, int, tuple | None]]:
    """(round, label, extraction, matching, change) in order: a b c d, then again from a (the attached
    matching process leaving) with fresh process ids, ``rounds`` times."""
    out = []
    for r in range(rounds):
        suffix = "" if r == 0 else f"-r{r + 1}"
        for label, n_ex, n_ma, change in CONFIGS:
            if change:
                change = (change[0], change[1], change[2] + suffix)
            elif r:
                change = ("leave", "matching", f"ma2{'' if r == 1 else f'-r{r}'}")
            out.append((r + 1, label, n_ex, n_ma, change))
    return out


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def input_data(which: str = "auto") -> dict:
    """The frames (name, encoding, bytes), the launch arguments for models and camera, and what they are."""
    if which == "real" or (which == "auto" and (EXAMPLE / "models").is_dir()):
        if not (EXAMPLE / "models").is_dir():
            raise SystemExit(f"bench scaling: the real MOPED data is not at {EXAMPLE}")
        images = sorted(p for p in (EXAMPLE / "images").iterdir() if p.suffix.lower() in SUFFIX_ENCODING)
        args = ["--models", str(EXAMPLE / "models"), "--camera", str(EXAMPLE / "camera.yaml")]
        what = f"the real MOPED frames ({len(images)} images, 1280x720) and 14 models"
    else:
        demo = ensure_demo()
        images = sorted(demo.images.iterdir())
        c = demo.camera
        args = ["--models", str(demo.models), "--intrinsics", f"{c.fx!r},{c.fy!r},{c.cx!r},{c.cy!r}"]
        what = f"the embedded demo ({len(images)} synthetic {c.width}x{c.height} frames, 3 card models)"
    frames = [(str(p), SUFFIX_ENCODING[p.suffix.lower()], p.read_bytes()) for p in images]
    return {"frames": frames, "launch_args": args, "what": what}


# -- processes and their CPU time --------------------------------------------------------------------------

def _stat(pid: int) -> tuple[int, float] | None:
    """(parent pid, CPU seconds: utime + stime of all its threads), or None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return int(fields[1]), (int(fields[11]) + int(fields[12])) / TICK


def graph_processes(launcher_pid: int, attached: dict[str, subprocess.Popen]) -> dict[int, tuple[str, str]]:
    """pid -> (process name, stage) of the launcher, its stage processes and the attached ones."""
    found = {launcher_pid: (LAUNCHER, "launcher")}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        st = _stat(int(d.name))
        if st is None or st[0] != launcher_pid:
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"--spec" in argv:
            spec = json.loads(argv[argv.index(b"--spec") + 1])
            found[int(d.name)] = (spec["node"], spec["stage"])
    for process_id, proc in attached.items():
        if proc.poll() is None:
            stage = proc.args[proc.args.index("--stage") + 1]
            found[proc.pid] = (process_id, stage)
    return found


def machine_busy_s() -> tuple[float, float]:
    """(busy, steal) CPU seconds of the whole machine since boot, from /proc/stat."""
    v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = v[3] + v[4]
    steal = v[7] if len(v) > 7 else 0
    return (sum(v[:8]) - idle - steal) / TICK, steal / TICK


def wait_for_quiet(limit_s: float, below: float = 0.3, sample_s: float = 2.0) -> float:
    """Wait up to ``limit_s`` for the machine's busy cores (other work: nothing of this benchmark runs yet) to
    fall below ``below``, sampled over ``sample_s``; the last sample's busy cores."""
    deadline = time.monotonic() + limit_s
    while True:
        b0, t0 = machine_busy_s()[0], time.monotonic()
        time.sleep(sample_s)
        busy = (machine_busy_s()[0] - b0) / (time.monotonic() - t0)
        if busy < below or time.monotonic() >= deadline:
            return busy
        progress(f"other work keeps {busy:.2f} cores busy; waiting for a quieter machine "
                 f"({deadline - time.monotonic():.0f} s more at most)")


@dataclass
class CpuSnapshot:
    at: float
    per_pid: dict  # pid -> CPU s
    names: dict  # pid -> (name, stage)
    machine: float
    steal: float
    own: float  # this benchmark's process

    @classmethod
    def take(cls, launcher_pid: int, attached: dict) -> "CpuSnapshot":
        names = graph_processes(launcher_pid, attached)
        per_pid = {}
        for pid in names:
            st = _stat(pid)
            if st is not None:
                per_pid[pid] = st[1]
        busy, steal = machine_busy_s()
        t = os.times()
        return cls(time.monotonic(), per_pid, names, busy, steal, t.user + t.system)


def cpu_between(a: CpuSnapshot, b: CpuSnapshot) -> dict:
    """CPU seconds per process (by name and by stage) between two snapshots, of the processes in both."""
    by_name, by_stage = {}, {}
    for pid, cpu in b.per_pid.items():
        if pid in a.per_pid:
            name, stage = b.names[pid]
            by_name[name] = cpu - a.per_pid[pid]
            by_stage[stage] = by_stage.get(stage, 0.0) + cpu - a.per_pid[pid]
    return {"wall_s": b.at - a.at, "graph_s": sum(by_name.values()), "by_name": by_name, "by_stage": by_stage,
            "machine_s": b.machine - a.machine, "steal_s": b.steal - a.steal, "bench_s": b.own - a.own}


# -- the run -----------------------------------------------------------------------------------------------

@dataclass
class Results:
    """What came back, in arrival order."""
    cond: threading.Condition = field(default_factory=threading.Condition)
    arrivals: list = field(default_factory=list)  # (monotonic time, frame id, by, timings_ms)
    done: set = field(default_factory=set)
    dropped: list = field(default_factory=list)
    sent: int = 0


def measure(frames: int = 36, warmup: int = 10, window: int = 8, data: str = "auto", rounds: int = 1,
            quiet_s: float = 0.0, stall_s: float = 120.0) -> dict:
    """Run the four configurations in one launched graph; see the module."""
    inp = input_data(data)
    idle_before = wait_for_quiet(quiet_s) if quiet_s > 0 else None
    images = inp["frames"]
    cmd = [sys.executable, "-m", "launcher.cli", "launch", "--source", "external", "--listen", "tcp/127.0.0.1:0",
           "--json", "--seed", "0", *inp["launch_args"]]
    t_start = time.monotonic()
    launch = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = LaunchStderr(launch.stderr)
    printed = []
    threading.Thread(target=lambda: [printed.append(1) for _ in launch.stdout], daemon=True).start()
    attached: dict[str, subprocess.Popen] = {}
    attached_err: dict[str, list] = {}
    session = None
    stop = threading.Event()
    res = Results()
    try:
        progress(f"launching the graph on {inp['what']}")
        deadline = time.time() + 180
        while not err.ready.wait(0.2):
            if launch.poll() is not None or time.time() > deadline:
                raise RuntimeError("graph did not start: " + err.tail())
        progress(f"graph ready at {err.endpoint} after {time.monotonic() - t_start:.1f} s")
        topics = Topics()
        session = zenoh.open(session_config("client", connect=[err.endpoint]))
        graph = graph_info(session)
        alive: set[str] = set()
        alive_prefix = f"moped/alive/{graph.run_id}/"

        def on_token(sample):
            key = str(sample.key_expr)[len(alive_prefix):]
            with res.cond:
                (alive.add if sample.kind == zenoh.SampleKind.PUT else alive.discard)(key)
                res.cond.notify_all()
        token_sub = session.liveliness().declare_subscriber(f"{alive_prefix}**", on_token, history=True)

        def on_result(sample):
            try:
                msg = decode(sample.payload.to_bytes(), str(sample.key_expr))
            except MessageError:
                return
            if not isinstance(msg, (Detections, FrameDropped)):
                return
            now = time.monotonic()
            with res.cond:
                if msg.frame_id in res.done:
                    return
                res.done.add(msg.frame_id)
                if isinstance(msg, FrameDropped):
                    res.dropped.append((msg.frame_id, msg.stage, msg.reason))
                else:
                    res.arrivals.append((now, msg.frame_id, dict(msg.by), dict(msg.timings_ms)))
                res.cond.notify_all()
        subs = [session.declare_subscriber(k, on_result) for k in (topics.detections, topics.dropped)]
        pub = session.declare_publisher(topics.ingress, congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        until = time.time() + 30
        while not pub.matching_status.matching and time.time() < until:
            time.sleep(0.02)

        def publish():
            """Keep ``window`` frames unfinished, the images in turn, until stopped."""
            i = 0
            while not stop.is_set():
                with res.cond:
                    if res.sent - len(res.done) >= window:
                        res.cond.wait(0.2)
                        continue
                    res.sent += 1
                name, encoding, blob = images[i % len(images)]
                now = time.time()
                pub.put(encode(Frame(i, name, encoding, blob, [], "uint8", {"source": [now, now]}), graph.run_id,
                               graph.database_hash))
                i += 1
        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()

        def wait_for(predicate, what: str, timeout: float = stall_s):
            """Wait (under res.cond) until ``predicate()``; fail if the graph exits or nothing moves."""
            with res.cond:
                last, moved = len(res.done), time.monotonic()
                while not predicate():
                    res.cond.wait(0.2)
                    if launch.poll() is not None:
                        raise RuntimeError(f"graph exited with code {launch.returncode} ({what}): " + err.tail())
                    if len(res.done) != last:
                        last, moved = len(res.done), time.monotonic()
                    if time.monotonic() - moved > timeout:
                        raise RuntimeError(f"no progress in {timeout:.0f} s while {what}: " + err.tail())

        def attach(stage: str, process_id: str):
            proc = subprocess.Popen([sys.executable, "-m", "launcher.cli", "worker", "--connect", err.endpoint,
                                     "--stage", stage, "--id", process_id], cwd=ROOT, stderr=subprocess.PIPE,
                                    text=True)
            lines = attached_err.setdefault(process_id, [])
            threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True).start()
            attached[process_id] = proc
            t0 = time.monotonic()
            token = f"worker/{stage}/{process_id}"

            def live():
                if proc.poll() is not None:
                    raise RuntimeError(f"moped worker {process_id} exited with {proc.returncode}: "
                                       + "".join(lines[-5:]))
                return token in alive
            wait_for(live, f"attaching {stage} {process_id}")
            progress(f"attached {stage} process {process_id}: live after {time.monotonic() - t0:.1f} s")

        def leave(stage: str, process_id: str):
            proc = attached.pop(process_id)
            t0 = time.monotonic()
            proc.send_signal(signal.SIGINT)
            proc.wait(30)
            wait_for(lambda: f"worker/{stage}/{process_id}" not in alive, f"{process_id} leaving")
            progress(f"{stage} process {process_id} left (Ctrl-C, exit code {proc.returncode}) after "
                     f"{time.monotonic() - t0:.1f} s")

        runs = []
        for round_, label, n_ex, n_ma, change in schedule(rounds):
            if change:
                (attach if change[0] == "attach" else leave)(*change[1:])
            with res.cond:
                first = len(res.arrivals)
            progress(f"round {round_}/{rounds}, {label} ({n_ex} extraction, {n_ma} matching): warm-up of {warmup} "
                     f"frames")
            wait_for(lambda: len(res.arrivals) >= first + warmup, f"{label}: warming up")
            before = CpuSnapshot.take(launch.pid, attached)
            with res.cond:
                t0 = res.arrivals[first + warmup - 1][0]
            step = max(1, frames // 4)
            for k in range(step, frames + step, step):
                k = min(k, frames)
                wait_for(lambda: len(res.arrivals) >= first + warmup + k, f"{label}: timing")
                with res.cond:
                    t = res.arrivals[first + warmup + k - 1][0]
                if k < frames:
                    progress(f"  {label}: {k}/{frames} frames, {k / (t - t0):.2f} frames/s so far")
            after = CpuSnapshot.take(launch.pid, attached)
            with res.cond:
                timed = res.arrivals[first + warmup:first + warmup + frames]
                dropped = len(res.dropped)
            t1 = timed[-1][0]
            run = summarise(label, n_ex, n_ma, timed, t1 - t0, cpu_between(before, after))
            run["dropped_so_far"], run["round"] = dropped, round_
            runs.append(run)
            progress(f"{label}: {run['fps']:.2f} frames/s; {run['cpu_per_frame_s'] * 1000:.0f} CPU-ms per frame "
                     f"-> CPU bound {run['bound_fps']:.2f} frames/s; {run['fps'] / run['bound_fps']:.2f} of it; "
                     f"cores busy: graph {run['graph_cores']:.2f}, other work {run['others_cores']:.2f} of {cores()}; "
                     f"extracted; matched by: {fmt_by(run)}")
        stop.set()
        publisher.join(10)
        wait_for(lambda: len(res.done) >= res.sent, "draining", timeout=60)
        end = session.declare_publisher(topics.end, congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        until = time.time() + 30
        while not end.matching_status.matching and time.time() < until:
            time.sleep(0.02)
        end.put(encode(EndOfStream(res.sent, []), graph.run_id, graph.database_hash))
        exit_code = launch.wait(60)
        for sub in subs:
            sub.undeclare()
        token_sub.undeclare()
        return {"what": inp["what"], "cores": cores(), "frames": frames, "warmup": warmup, "window": window,
                "rounds": rounds, "others_before": idle_before,
                "images": len(images), "sent": res.sent, "completed": len(res.arrivals), "dropped": res.dropped,
                "printed": len(printed), "exit_code": exit_code, "seconds": time.monotonic() - t_start,
                "runs": runs}
    finally:
        stop.set()
        for proc in attached.values():
            stop_process(proc, signal.SIGINT)
        if session is not None:
            session.close()
        stop_process(launch)


def summarise(label: str, n_ex: int, n_ma: int, timed: list, seconds: float, cpu: dict) -> dict:
    """One configuration's raw sums from its timed results and the CPU used meanwhile (``derive`` adds the
    rates; ``pool`` adds up the rounds)."""
    by: dict[str, dict[str, int]] = {"extraction": {}, "matching": {}}
    busy_sum: dict[str, float] = {}
    busy_n: dict[str, int] = {}
    for _, _, who, timings in timed:
        for stage in by:
            process = who.get(stage, "?")
            by[stage][process] = by[stage].get(process, 0) + 1
        for step, ms in timings.items():
            busy_sum[step] = busy_sum.get(step, 0.0) + ms
            busy_n[step] = busy_n.get(step, 0) + 1
    raw = {"label": label, "extraction": n_ex, "matching": n_ma, "frames": len(timed), "seconds": seconds,
           "cpu_wall_s": cpu["wall_s"], "graph_cpu_s": cpu["graph_s"], "machine_cpu_s": cpu["machine_s"],
           "steal_cpu_s": cpu["steal_s"], "bench_cpu_s": cpu["bench_s"], "cpu_by_stage_s": cpu["by_stage"],
           "cpu_by_process_s": cpu["by_name"], "busy_sum_ms": busy_sum, "busy_n": busy_n, "by": by}
    return derive(raw)


def _add(a: dict, b: dict) -> dict:
    return {k: a.get(k, 0) + b.get(k, 0) for k in {**a, **b}}


def pool(runs: list[dict]) -> dict:
    """The rounds of one configuration as one: frames, seconds and CPU added up."""
    out = {k: runs[0][k] for k in ("label", "extraction", "matching")}
    for k in ("frames", "seconds", "cpu_wall_s", "graph_cpu_s", "machine_cpu_s", "steal_cpu_s", "bench_cpu_s"):
        out[k] = sum(r[k] for r in runs)
    out["by"] = {}
    for k in ("cpu_by_stage_s", "cpu_by_process_s", "busy_sum_ms", "busy_n"):
        out[k] = {}
        for r in runs:
            out[k] = _add(out[k], r[k])
    for stage in ("extraction", "matching"):
        out["by"][stage] = {}
        for r in runs:
            out["by"][stage] = _add(out["by"][stage], r["by"][stage])
    out = derive(out)
    out["fps_rounds"] = [r["fps"] for r in runs]
    return out


def derive(raw: dict) -> dict:
    """Rates: frames/s, CPU per frame and the CPU bound, cores busy (the graph's, the machine's, other work's:
    neither the graph nor this benchmark), the bound on the cores other work left, each step's mean busy ms."""
    n, wall, ncores = raw["frames"], raw["cpu_wall_s"], cores()
    per_frame = raw["graph_cpu_s"] / n
    others = max(0.0, (raw["machine_cpu_s"] - raw["graph_cpu_s"] - raw["bench_cpu_s"]) / wall)
    return {**raw, "fps": n / raw["seconds"], "cpu_per_frame_s": per_frame, "bound_fps": ncores / per_frame,
            "left_bound_fps": max(0.0, ncores - others) / per_frame,
            "graph_cores": raw["graph_cpu_s"] / wall, "machine_cores": raw["machine_cpu_s"] / wall,
            "others_cores": others, "steal_cores": raw["steal_cpu_s"] / wall, "bench_cores": raw["bench_cpu_s"] / wall,
            "cpu_by_stage_ms": {s: 1000 * v / n for s, v in sorted(raw["cpu_by_stage_s"].items(), key=lambda x: -x[1])},
            "busy_ms": {s: raw["busy_sum_ms"][s] / raw["busy_n"][s] for s in raw["busy_sum_ms"]}}


def pooled(result: dict) -> list[dict]:
    """One row per configuration, its rounds pooled, in the order of CONFIGS."""
    return [pool([r for r in result["runs"] if r["label"] == label]) for label, *_ in CONFIGS]


# -- the report --------------------------------------------------------------------------------------------

def stage_capacity(row: dict) -> dict:
    """Frames per second extraction and matching could each give at most: its processes x 1000 / its mean
    busy ms per frame (each process single-threaded, with a core of its own)."""
    out = {}
    for step, stage in (("extract", "extraction"), ("match", "matching")):
        if row["busy_ms"].get(step):
            out[stage] = row[stage] * 1000 / row["busy_ms"][step]
    return out


def share(row: dict, stage: str) -> float:
    return row["cpu_by_stage_ms"].get(stage, 0.0) / (row["cpu_per_frame_s"] * 1000)


def limiter(row: dict) -> str:
    """What holds a configuration back: the cores (what the graph got of them is full), or a stage whose
    processes are busy all the time (frames/s near processes x 1000 / busy ms), or neither."""
    if row["fps"] >= 0.85 * row["left_bound_fps"]:
        return "the CPU" + (f" (other work took {row['others_cores']:.2f} cores)" if row["others_cores"] > 0.1 else "")
    cap = stage_capacity(row)
    for stage in ("extraction", "matching"):
        if stage in cap and row["fps"] >= 0.85 * cap[stage]:
            n = row[stage]
            return f"its {'one' if n == 1 else n} {stage} process{'es' if n > 1 else ''}"
    return "neither the CPU nor extraction or matching: the hand-offs between stages"


def verdict(rows: list[dict], ncores: int) -> str:
    """Where the limit is, in words, from the measured numbers."""
    a, b, c, d = rows
    cap = {k: stage_capacity(r) for k, r in zip("abcd", rows)}
    best = max(rows, key=lambda r: r["fps"] / r["left_bound_fps"] if r["extraction"] > 1 else 0)
    text = (f"With one extraction process, (a) {a['fps']:.2f} and (d) {d['fps']:.2f} frames/s, that process "
            f"can give at most {cap['a']['extraction']:.2f} and {cap['d']['extraction']:.2f} frames/s (busy "
            f"{a['busy_ms']['extract']:.0f} / {d['busy_ms']['extract']:.0f} ms a frame): "
            + (f"both are limited by {limiter(a)}" if limiter(a) == limiter(d) else
               f"(a) is limited by {limiter(a)}, (d) by {limiter(d)}") + f", at {a['fps'] / a['bound_fps']:.2f} and {d['fps'] / d['bound_fps']:.2f}"
            f" of the CPU bound. With two, (b) {b['fps']:.2f} and (c) {c['fps']:.2f} frames/s are "
            f"{b['fps'] / b['bound_fps']:.2f} and {c['fps'] / c['bound_fps']:.2f} of the CPU bound "
            f"({b['fps'] / b['left_bound_fps']:.2f} and {c['fps'] / c['left_bound_fps']:.2f} of the bound on the "
            f"cores other work left): " + (f"both are limited by {limiter(b)}" if limiter(b) == limiter(c) else
                                           f"(b) is limited by {limiter(b)}, (c) by {limiter(c)}") + ". A second matching "
            f"process gives {c['fps'] / b['fps']:.2f}x with two extraction processes ({b['fps'] / b['left_bound_fps']:.2f}"
            f" -> {c['fps'] / c['left_bound_fps']:.2f} of the bound on the cores left) and {d['fps'] / a['fps']:.2f}x "
            f"with one: matching is {100 * share(c, 'matching'):.0f}% of the CPU and one matching process could "
            f"match {cap['a']['matching']:.1f} frames/s. ")
    if best["fps"] >= 0.85 * best["left_bound_fps"]:
        text += (f"**The limit is the CPU, spent mostly in extraction**: {ncores} cores / "
                 f"{best['cpu_per_frame_s'] * 1000:.0f} CPU-ms per frame = {best['bound_fps']:.2f} frames/s, of which "
                 f"extraction (SIFT) is {100 * share(best, 'extraction'):.0f}%; "
                 + ("one extraction process cannot keep both cores busy, " if "extraction" in limiter(a) else "")
                 + f"two reach the bound, and no further process of either stage can raise it on {ncores} cores "
                 f"(more cores or machines can).")
    else:
        text += (f"**Even with two extraction processes the graph stays below the CPU bound** ({best['label']}: "
                 f"{best['fps'] / best['left_bound_fps']:.2f} of the bound on the cores left); it is limited by "
                 f"{limiter(best)}; extraction is {100 * share(best, 'extraction'):.0f}% of the CPU per frame.")
    return text


def fmt_by(row: dict) -> str:
    return "; ".join(", ".join(f"{p} {n}" for p, n in sorted(row["by"][s].items())) for s in ("extraction", "matching"))


def write_report(result: dict, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    (out / "scaling.json").write_text(json.dumps(result, indent=1))
    ncores = result["cores"]
    rows = pooled(result)
    rounds = result["rounds"]
    lines = [
        "# Throughput with extraction and matching attached at run time (`moped bench scaling`)", "",
        f"One `moped launch --source external` graph on {result['what']}; {ncores} cores. Frames are published "
        f"on `input/frames` with {result['window']} unfinished at a time (the source keeps 4 in flight), so the "
        f"graph never waits for input. The configurations follow one another in that graph, changed with "
        f"`moped worker` ({rounds} round{'s' if rounds > 1 else ''} of a b c d"
        + (", each later round starting with the attached matching process leaving" if rounds > 1 else "")
        + f"); after each change {result['warmup']} frames warm up, then {result['frames']} are timed"
        + (" (the rounds pooled)" if rounds > 1 else "") + ". CPU: utime + stime (/proc) of every graph process "
        f"(the launcher with its zenoh router, the stage processes, the attached ones) over the timed frames; "
        f"the CPU bound is {ncores} cores / CPU-s per frame; *other work* is what the machine's other processes "
        f"used meanwhile (/proc/stat, less the graph and this benchmark). Whole run {result['seconds']:.0f} s; "
        f"{result['sent']} frames sent, {result['completed']} completed, {len(result['dropped'])} dropped.", "",
        "| configuration | extraction | matching | frames/s" + (" (each round)" if rounds > 1 else "")
        + " | CPU-ms per frame | CPU bound frames/s | of the bound | cores busy: graph / other work "
        "| bound on the cores left | of it | limited by | frames extracted; matched by |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        each = f" ({', '.join(f'{v:.2f}' for v in r['fps_rounds'])})" if rounds > 1 else ""
        lines.append(f"| {r['label']} | {r['extraction']} | {r['matching']} | **{r['fps']:.2f}**{each} | "
                     f"{r['cpu_per_frame_s'] * 1000:.0f} | {r['bound_fps']:.2f} | **{r['fps'] / r['bound_fps']:.2f}** | "
                     f"{r['graph_cores']:.2f} / {r['others_cores']:.2f} | {r['left_bound_fps']:.2f} | "
                     f"{r['fps'] / r['left_bound_fps']:.2f} | {limiter(r)} | {fmt_by(r)} |")
    stages = list(dict.fromkeys(s for r in rows for s in r["cpu_by_stage_ms"]))
    lines += ["", "CPU-ms per frame by stage (all its processes; share of the graph's), and each step's mean time "
                  "inside its stage (the results' `timings_ms`, wall ms):", "",
              "| stage | " + " | ".join(r["label"] for r in rows) + " |", "|---|" + "---|" * len(rows)]
    for s in stages:
        lines.append(f"| {s} | " + " | ".join(f"{r['cpu_by_stage_ms'].get(s, 0):.0f} ({100 * share(r, s):.0f}%)"
                                             for r in rows) + " |")
    lines.append("| all graph processes | " + " | ".join(f"{r['cpu_per_frame_s'] * 1000:.0f}" for r in rows) + " |")
    for step in dict.fromkeys(k for r in rows for k in r["busy_ms"]):
        lines.append(f"| busy in `{step}` | " + " | ".join(f"{r['busy_ms'].get(step, float('nan')):.0f}"
                                                           for r in rows) + " |")
    lines.append("| extraction / matching can give at most, frames/s (processes x 1000 / busy ms) | " + " | ".join(
        " / ".join(f"{v:.1f}" for v in stage_capacity(r).values()) for r in rows) + " |")
    lines.append("| this benchmark's own process, cores | " + " | ".join(f"{r['bench_cores']:.2f}" for r in rows)
                 + " |")
    lines += ["", f"**Where the limit is.** {verdict(rows, ncores)}", "", "![scaling](scaling.png)", ""]
    path = out / "scaling.md"
    path.write_text("\n".join(lines))
    plot(result, rows, out / "scaling.png")
    return path


def plot(result: dict, rows: list[dict], path: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4.6))
    y = list(range(len(rows)))
    a.barh(y, [r["fps"] for r in rows], color="tab:blue", label="measured")
    a.scatter([r["bound_fps"] for r in rows], y, color="tab:red", marker="|", s=600, linewidths=3,
              label="CPU bound (cores / CPU-s per frame)")
    a.scatter([r["left_bound_fps"] for r in rows], y, color="tab:orange", marker="|", s=600, linewidths=3,
              label="bound on the cores other work left")
    for i, r in enumerate(rows):
        a.text(r["fps"] - 0.05, i, f"{r['fps']:.2f}", va="center", ha="right", fontsize=9, color="white")
    a.set_yticks(y, [f"{r['label']}\n({r['extraction']} extraction, {r['matching']} matching)" for r in rows])
    a.invert_yaxis()
    a.set_xlabel("frames per second")
    a.set_title(f"throughput, one graph, {result['cores']} cores")
    a.legend(loc="upper center", bbox_to_anchor=(0.4, -0.15), ncol=3, fontsize=7, markerscale=0.35)
    left = [0.0] * len(rows)
    for s in dict.fromkeys(s for r in rows for s in r["cpu_by_stage_ms"]):
        v = [r["cpu_by_stage_ms"].get(s, 0) for r in rows]
        b.barh(y, v, left=left, label=s)
        left = [l + x for l, x in zip(left, v)]
    b.set_yticks(y, [r["label"] for r in rows])
    b.invert_yaxis()
    b.set_xlabel("CPU-ms per frame, by stage")
    b.set_title("where the CPU goes")
    b.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


FRAMES, WARMUP, WINDOW, ROUNDS, QUIET_S = 36, 10, 8, 2, 30.0  # the defaults: about 2.5 minutes on 2 cores


def run(frames: int = FRAMES, warmup: int = WARMUP, window: int = WINDOW, data: str = "auto", rounds: int = ROUNDS,
        out: Path = RESULTS, quiet_s: float = 0.0) -> Path:
    result = measure(frames, warmup, window, data, rounds, quiet_s)
    path = write_report(result, Path(out))
    progress(f"wrote {path}")
    return path


def cmd_scaling(args) -> int:
    """``moped bench scaling`` (and ``python -m bench.bench_scaling``); unset options take the defaults."""
    pick = lambda name, default: default if getattr(args, name, None) is None else getattr(args, name)  # noqa: E731
    path = run(pick("frames", FRAMES), pick("warmup", WARMUP), pick("window", WINDOW), pick("data", "auto"),
               pick("rounds", ROUNDS), Path(args.out) if getattr(args, "out", None) else RESULTS,
               pick("quiet", QUIET_S))
    print(path.read_text())
    return 0


def add_options(p) -> None:
    p.add_argument("--frames", type=int, help=f"scaling: timed frames per configuration and round (default {FRAMES})")
    p.add_argument("--warmup", type=int, help=f"scaling: frames let by after each change (default {WARMUP})")
    p.add_argument("--window", type=int, help=f"scaling: frames unfinished at a time (default {WINDOW})")
    p.add_argument("--rounds", type=int, help=f"scaling: times the four configurations are run (default {ROUNDS})")
    p.add_argument("--data", choices=["auto", "real", "demo"],
                   help="scaling: the real frames (auto: when ../shared/moped-example is there) or the demo's")
    p.add_argument("--quiet", type=float, metavar="S",
                   help=f"scaling: wait up to S s for other work on the machine to calm down (default {QUIET_S:g})")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Throughput with extraction and matching processes attached at "
                                                 "run time, against the CPU bound, in one graph.")
    add_options(parser)
    parser.add_argument("--out", help="folder for scaling.md, .json, .png (default bench/results)")
    return cmd_scaling(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
