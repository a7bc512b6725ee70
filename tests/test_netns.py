"""Network faults across hosts (root only): a worker on a second "host", a network namespace joined to
this one by a veth pair, serves the graph over TCP; its link is cut mid-run and comes back.

Shown: the router notices the silent link within the lease (stages.node.session_config), the worker's
liveliness token goes, its unanswered clusters are dispatched to the local worker and every frame
completes with the in-process poses; when the link returns the same worker process reconnects by itself,
its token reappears and it gets work again. The namespace, the veth pair and the worker are always
removed, pass or fail. 10.213.N.0/30 is the only non-loopback address the project uses, here only.
"""
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import pytest
import yaml
import zenoh

from common.detect.camera import load_camera
from common.wire.messages import Hypotheses, MatchesMsg, MessageError, decode
from real_data import CAMERA, IMAGES, MODELS, needs_real_data
from stages.node import graph_info, session_config
from test_graph import ROOT, Launch, assert_same, in_process

REPEATS = 4  # the six real frames four times over: the run outlasts the cut (3 s lease) and the rejoin


def ip(*args, ns=None, check=True):
    cmd = (["ip", "netns", "exec", ns, "ip"] if ns else ["ip"]) + list(args)
    return subprocess.run(cmd, capture_output=True, text=True, check=check, timeout=20)


@dataclass
class Link:
    ns: str           # the remote host's namespace
    host_dev: str     # this host's end of the veth pair
    remote_dev: str   # the remote end, inside ns
    host_ip: str
    remote_ip: str

    def cut(self):
        ip("link", "set", "dev", self.remote_dev, "down", ns=self.ns)

    def restore(self):
        ip("link", "set", "dev", self.remote_dev, "up", ns=self.ns)


def free_subnet() -> int:
    """A third octet N with no 10.213.N.x address on this host (two runs side by side stay apart)."""
    used = ip("-o", "-4", "addr", "show").stdout
    for k in range(256):
        n = (os.getpid() + k) % 256
        if f"10.213.{n}." not in used:
            return n
    pytest.skip("no free 10.213.N.0/30 subnet")


@pytest.fixture
def netns_link():
    if os.geteuid() != 0:
        pytest.skip("needs root: creates a network namespace and a veth pair")
    if shutil.which("ip") is None:
        pytest.skip("needs iproute2's `ip` command")
    pid = os.getpid()
    ns, host_dev, remote_dev = f"moped-test-{pid}", f"mpd{pid}h", f"mpd{pid}r"
    made = ip("netns", "add", ns, check=False)
    if made.returncode != 0:
        pytest.skip(f"`ip netns add` unavailable: {made.stderr.strip()}")
    try:
        made = ip("link", "add", host_dev, "type", "veth", "peer", "name", remote_dev, check=False)
        if made.returncode != 0:
            pytest.skip(f"cannot create a veth pair: {made.stderr.strip()}")
        n = free_subnet()
        link = Link(ns, host_dev, remote_dev, f"10.213.{n}.1", f"10.213.{n}.2")
        ip("link", "set", "dev", remote_dev, "netns", ns)
        ip("addr", "add", f"{link.host_ip}/30", "dev", host_dev)
        ip("link", "set", "dev", host_dev, "up")
        ip("addr", "add", f"{link.remote_ip}/30", "dev", remote_dev, ns=ns)
        ip("link", "set", "dev", remote_dev, "up", ns=ns)
        ip("link", "set", "dev", "lo", "up", ns=ns)
        ran = subprocess.run(["ip", "netns", "exec", ns, "true"], capture_output=True, text=True, timeout=20)
        if ran.returncode != 0:
            pytest.skip(f"`ip netns exec` unavailable: {ran.stderr.strip()}")
        yield link
    finally:
        # Whatever still runs in the namespace is ours (the worker, if a failure left it there).
        pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
        for p in pids:
            try:
                os.kill(int(p), signal.SIGKILL)
            except (OSError, ValueError):
                pass
        ip("link", "del", host_dev, check=False)  # deletes both ends
        ip("netns", "del", ns, check=False)


class Watch:
    """What the test's own session sees: the remote worker's token coming and going, and who answers."""

    def __init__(self, endpoint: str, worker: str):
        self.events: list[tuple[float, str]] = []       # (time, "PUT" or "DELETE") of the worker's token
        self.results: list[tuple[float, str, int]] = []  # (time, worker, frame id) of coarse Hypotheses
        self._lock = threading.Lock()
        self.session = zenoh.open(session_config("client", connect=[endpoint]))
        run = graph_info(self.session).run_id
        self.session.liveliness().declare_subscriber(f"moped/alive/{run}/worker/coarse/{worker}", self._on_token,
                                                     history=True)
        self.session.declare_subscriber("moped/hypotheses/coarse", self._on_result)

    def _on_token(self, sample):
        with self._lock:
            self.events.append((time.time(), "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"))

    def _on_result(self, sample):
        try:
            msg = decode(sample.payload.to_bytes(), str(sample.key_expr), Hypotheses)
        except MessageError:
            return
        with self._lock:
            self.results.append((time.time(), msg.worker, msg.frame_id))

    def token(self, kind: str, after: float) -> float | None:
        with self._lock:
            return next((t for t, k in self.events if k == kind and t >= after), None)

    def answers(self, worker: str, after: float = 0.0) -> list[int]:
        with self._lock:
            return [f for t, w, f in self.results if w == worker and t >= after]

    def close(self):
        self.session.close()


def wait_for(what: str, condition, timeout: float, diagnostics):
    deadline = time.time() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.time() > deadline:
            pytest.fail(f"{what}: not within {timeout:g} s\n{diagnostics()}")
        time.sleep(0.05)


def real_frames_and_flow(tmp_path, repeats):
    """The real frames ``repeats`` times over (symlinks), and a dataflow with one local coarse worker (its id
    is then plain "coarse")."""
    frames = tmp_path / "frames"
    frames.mkdir()
    images = [frames / f"{r}_{p.name}" for r in range(repeats) for p in sorted(IMAGES.glob("*.jpg"))]
    for path in images:
        path.symlink_to(IMAGES / path.name.split("_", 1)[1])
    flow = yaml.safe_load((ROOT / "dataflow.yaml").read_text())
    next(n for n in flow["nodes"] if n["id"] == "coarse")["replicas"] = 1
    flow_file = tmp_path / "dataflow.yaml"
    flow_file.write_text(yaml.safe_dump(flow))
    return frames, images, flow_file


def stop_remote_and_graph(remote, launch, grace=15):
    """SIGTERM the remote process (SIGKILL after ``grace`` s) and the launch, whatever state they are in."""
    if remote is not None and remote.poll() is None:
        remote.send_signal(signal.SIGTERM)
        try:
            remote.wait(grace)
        except subprocess.TimeoutExpired:
            remote.kill()
            remote.wait()
    if launch.proc.poll() is None:
        launch.proc.send_signal(signal.SIGTERM)
        launch.proc.communicate(timeout=30)


def assert_in_process(results, images, diagnostics=lambda: ""):
    """The results are the real frames' in-process detections, in order (no frame lost, none dropped); a lost
    frame is named with ``diagnostics()`` (the launcher's stderr says which stage dropped it, and why)."""
    reference = dict(zip(sorted(p.name for p in IMAGES.glob("*.jpg")),
                         in_process(MODELS, load_camera(CAMERA), sorted(IMAGES.glob("*.jpg")))))
    printed = [r["image"] for r in results]
    assert printed == [str(p) for p in images], \
        f"frames missing: {sorted(set(map(str, images)) - set(printed))}\n{diagnostics()}"
    assert_same(results, [reference[p.name.split("_", 1)[1]] for p in images])


@needs_real_data
def test_a_remote_worker_cut_off_mid_run_has_its_work_reassigned_and_rejoins_when_its_link_returns(
        tmp_path, netns_link):
    link = netns_link
    # One local coarse worker beside the remote one: both get clusters.
    frames, images, flow_file = real_frames_and_flow(tmp_path, REPEATS)

    launch = Launch(str(flow_file), "--models", str(MODELS), "--camera", str(CAMERA),
                    "--source", f"images:{frames}", "--listen", f"tcp/{link.host_ip}:0")
    worker = watch = None
    worker_log = tmp_path / "remote-worker.log"
    timeline: list[str] = []
    t0 = time.time()

    def mark(text):
        timeline.append(f"{time.time() - t0:6.2f} s  {text}")

    def diagnostics():
        remote = worker_log.read_text() if worker_log.exists() else ""
        return ("timeline:\n" + "\n".join(timeline) + "\nlauncher stderr:\n" + "".join(launch.stderr) +
                "\nremote worker:\n" + remote)

    try:
        endpoint = launch.wait_listening()
        assert endpoint.startswith(f"tcp/{link.host_ip}:"), endpoint
        mark(f"graph listening on {endpoint}")
        with open(worker_log, "w") as out:
            worker = subprocess.Popen(["ip", "netns", "exec", link.ns, sys.executable, "-m", "launcher.cli",
                                       "worker", "--connect", endpoint, "--pass", "coarse", "--id", "remote"],
                                      cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
        watch = Watch(endpoint, "remote")
        wait_for("the remote worker's token", lambda: watch.token("PUT", 0), 60, diagnostics)
        mark("remote worker live")
        wait_for("a result from the remote worker", lambda: watch.answers("remote"), 60, diagnostics)
        mark(f"remote answered frame {watch.answers('remote')[0]}")

        cut = time.time()
        link.cut()
        mark("link cut")
        gone = wait_for("the remote worker's token gone after the cut", lambda: watch.token("DELETE", cut), 20,
                        diagnostics)
        mark("remote token gone")
        reassigned = wait_for("its clusters reassigned",
                              lambda: [line for line in launch.stderr if "worker remote left" in line], 20,
                              diagnostics)
        mark(f"reassigned: {reassigned[0].strip()}")
        restored = time.time()
        link.restore()
        mark("link restored")
        back = wait_for("the remote worker's token back", lambda: watch.token("PUT", restored), 30, diagnostics)
        mark("remote token back")
        again = wait_for("work for the rejoined worker", lambda: watch.answers("remote", back), 60, diagnostics)
        mark(f"remote answered frame {again[0]} again")
        results = launch.results()
        mark("run complete")
        rejoined_same_process = worker.poll() is None
    finally:
        if watch is not None:
            watch.close()
        stop_remote_and_graph(worker, launch, grace=10)
    print("\n".join(timeline))

    assert_in_process(results, images, diagnostics)
    assert gone - cut < 8.0, f"the cut link was noticed after {gone - cut:.1f} s (lease 3 s)\n{diagnostics()}"
    assert all("reassigned to coarse" in line for line in reassigned), diagnostics()
    left_frames = [int(line.split("frame ")[1].split(":")[0]) for line in reassigned]
    assert max(again) > max(left_frames), f"no new work after the rejoin\n{diagnostics()}"
    assert rejoined_same_process, f"the remote worker exited instead of reconnecting\n{diagnostics()}"


class StageWatch:
    """The remote processes' tokens (``alive/<run>/worker/<stage>/<id>``) coming and going, and which
    extraction and matching processes each frame's matches came from."""

    def __init__(self, endpoint: str):
        self.tokens: list[tuple[float, str, str]] = []      # (time, "PUT" or "DELETE", stage/id)
        self.matched: list[tuple[float, str, str, int]] = []  # (time, extraction, matching, frame id)
        self._lock = threading.Lock()
        self.session = zenoh.open(session_config("client", connect=[endpoint]))
        run = graph_info(self.session).run_id
        self._alive = f"moped/alive/{run}/worker/"
        self.session.liveliness().declare_subscriber(self._alive + "**", self._on_token, history=True)
        self.session.declare_subscriber("moped/matches", self._on_matches)
        self.sent: list[float] = []  # when the source sent the remote extraction a frame
        self.session.declare_subscriber("moped/frames/remote-extraction", lambda _: self.sent.append(time.time()))

    def _on_token(self, sample):
        kind = "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"
        with self._lock:
            self.tokens.append((time.time(), kind, str(sample.key_expr)[len(self._alive):]))

    def _on_matches(self, sample):
        try:
            msg = decode(sample.payload.to_bytes(), str(sample.key_expr), MatchesMsg)
        except MessageError:
            return
        with self._lock:
            self.matched.append((time.time(), msg.by["extraction"], msg.by["matching"], msg.frame_id))

    def live(self, names: list[str], kind: str, after: float) -> bool:
        with self._lock:
            return all(any(k == kind and n == name and t >= after for t, k, n in self.tokens) for name in names)

    def by(self, process: str, after: float = 0.0) -> list[int]:
        with self._lock:
            return [f for t, e, m, f in self.matched if t >= after and process in (e, m)]

    def close(self):
        self.session.close()


REMOTE = ["extraction/remote-extraction", "matching/remote-matching", "coarse/remote-both", "fine/remote-both"]


@needs_real_data
def test_a_remote_stage_all_with_no_files_gives_in_process_results_loses_no_frame_when_cut_off_and_rejoins(
        tmp_path, netns_link):
    link = netns_link
    frames, images, flow_file = real_frames_and_flow(tmp_path, 2 * REPEATS)
    # The second host: an empty working directory and an empty cache (no model files, no camera file).
    remote_home = tmp_path / "remote-host"
    (remote_home / "cache").mkdir(parents=True)
    env = {**os.environ, "HOME": str(remote_home), "XDG_CACHE_HOME": str(remote_home / "cache")}

    launch = Launch(str(flow_file), "--models", str(MODELS), "--camera", str(CAMERA),
                    "--source", f"images:{frames}", "--listen", f"tcp/{link.host_ip}:0")
    remote = watch = None
    remote_log = tmp_path / "remote.log"
    timeline: list[str] = []
    t0 = time.time()

    def mark(text):
        timeline.append(f"{time.time() - t0:6.2f} s  {text}")

    def diagnostics():
        return ("timeline:\n" + "\n".join(timeline) + "\nlauncher stderr:\n" + "".join(launch.stderr) +
                "\nremote:\n" + (remote_log.read_text() if remote_log.exists() else ""))

    try:
        endpoint = launch.wait_listening()
        with open(remote_log, "w") as out:
            remote = subprocess.Popen(["ip", "netns", "exec", link.ns, sys.executable, "-m", "launcher.cli",
                                       "worker", "--connect", endpoint, "--stage", "all", "--id", "remote"],
                                      cwd=remote_home, env=env, stdout=out, stderr=subprocess.STDOUT)
        watch = StageWatch(endpoint)
        wait_for("the remote processes' tokens", lambda: watch.live(REMOTE, "PUT", 0), 90, diagnostics)
        mark("remote extraction, matching and worker live")
        wait_for("frames through the remote extraction and matching",
                 lambda: watch.by("remote-extraction") and watch.by("remote-matching"), 60, diagnostics)
        mark("remote extraction and matching got frames")
        asked = time.time()
        wait_for("a frame sent to the remote extraction", lambda: watch.sent and watch.sent[-1] > asked, 60,
                 diagnostics)
        cut = time.time()
        link.cut()  # the remote holds that frame now
        mark("link cut")
        wait_for("the remote tokens gone", lambda: watch.live(REMOTE, "DELETE", cut), 20, diagnostics)
        mark("remote tokens gone")
        restored = time.time()
        link.restore()
        mark("link restored")
        wait_for("the remote tokens back", lambda: watch.live(REMOTE, "PUT", restored), 30, diagnostics)
        back = time.time()
        mark("remote tokens back")
        wait_for("frames through the rejoined remote", lambda: watch.by("remote-extraction", back), 60, diagnostics)
        mark("the rejoined remote extraction got frames")
        results = launch.results()
        mark("run complete")
        rejoined_same_processes = remote.poll() is None
    finally:
        if watch is not None:
            watch.close()
        stop_remote_and_graph(remote, launch)
    print("\n".join(timeline))

    assert_in_process(results, images, diagnostics)  # no frame lost, none dropped
    assert any("moped[source]: remote-extraction left: frames " in line for line in launch.stderr), diagnostics()
    by = [r["by"] for r in results]
    assert any(b["extraction"] == "remote-extraction" for b in by) and \
        any(b["matching"] == "remote-matching" for b in by), by
    assert rejoined_same_processes, f"the remote processes exited instead of reconnecting\n{diagnostics()}"
    # what the remote matching process used came over zenoh, into its cache
    assert [p.name for p in remote_home.iterdir()] == ["cache"]
    assert list((remote_home / "cache").glob("moped-flow/databases/*")), "the remote fetched no database"
