"""``moped replay`` with rosbag2's flags (issue 17): ``-r/--rate``, ``-l/--loop``, ``--start-offset``, ``--topics``,
``--exclude-topics`` and ``--start-paused``, the older names kept. Each replay is a real ``moped replay`` process
publishing on loopback to a zenoh router session of the test's, whose subscriber counts what arrives."""
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
import zenoh

from common.recording.mcap_file import REPLAYABLE, Recorder, RecordingReader
from launcher.cli import build_parser
from launcher.graph import free_endpoint
from stages.node import session_config
from test_recording import SAMPLE

ROOT = Path(__file__).resolve().parents[1]


class Listener:
    """A zenoh router on a free loopback port with a subscriber on ``moped/**``: what a replay publishes."""

    def __init__(self):
        self.endpoint = free_endpoint("tcp/127.0.0.1:0")
        self.session = zenoh.open(session_config("router", listen=[self.endpoint]))
        self.received: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber("moped/**", self._on_sample)

    def _on_sample(self, sample):
        with self._lock:
            self.received.append((str(sample.key_expr), sample.payload.to_bytes()))

    def counts(self) -> Counter:
        with self._lock:
            return Counter(topic for topic, _ in self.received)

    def payloads(self, topic: str) -> list[bytes]:
        with self._lock:
            return [p for t, p in self.received if t == topic]

    def close(self):
        self._sub.undeclare()
        self.session.close()


@pytest.fixture
def listener():
    it = Listener()
    yield it
    it.close()


def replay(listener: Listener, *args, **kw) -> subprocess.CompletedProcess:
    done = subprocess.run([sys.executable, "-m", "launcher.cli", "replay", *map(str, args), "--connect",
                           listener.endpoint], cwd=ROOT, capture_output=True, text=True, timeout=120, **kw)
    assert done.returncode == 0, done.stderr
    time.sleep(0.3)  # the last samples' way from the router's callback
    return done


def recorded_counts(path) -> Counter:
    return Counter(r.topic for r in RecordingReader(path) if r.encoding in REPLAYABLE)


def ticks(path: Path, n: int = 20, step_s: float = 0.1) -> Path:
    """A recording of ``n`` messages on ``moped/test/tick``, ``step_s`` apart, each payload its index."""
    recorder = Recorder(path)
    t0 = time.time_ns()
    for i in range(n):
        recorder.add("moped/test/tick", str(i).encode(), t0 + int(i * step_s * 1e9))  # no message: raw bytes
    recorder.close()
    return path


def test_exclude_topics_leaves_those_topics_out_of_a_real_replay(listener):
    want = recorded_counts(SAMPLE)
    excluded = {t for t in want if t.startswith(("moped/work/", "moped/hypotheses/"))}
    assert excluded and len(excluded) < len(want)
    replay(listener, SAMPLE, "-r", "4", "--exclude-topics", "moped/work/**", "moped/hypotheses/*")
    assert listener.counts() == Counter({t: n for t, n in want.items() if t not in excluded})


def test_exclude_topics_applies_after_topics(listener):
    replay(listener, SAMPLE, "--rate", "4", "--topics", "moped/frames/*", "moped/matches", "moped/detections",
           "--exclude-topics", "moped/matches")
    want = recorded_counts(SAMPLE)
    assert listener.counts() == Counter({"moped/frames/extraction": want["moped/frames/extraction"],
                                         "moped/detections": want["moped/detections"]})


@pytest.mark.parametrize("flag", ["--start-offset", "--start"])
def test_start_offset_skips_the_first_seconds(tmp_path, listener, flag):
    path = ticks(tmp_path / "ticks.mcap")  # messages at 0.0, 0.1, ... 1.9 s
    replay(listener, path, flag, "1.05", "-r", "2")
    assert listener.payloads("moped/test/tick") == [str(i).encode() for i in range(11, 20)]


def test_the_aliases_parse_to_the_same_options():
    parse = build_parser().parse_args
    new = vars(parse(["replay", "x.mcap", "-r", "2.5", "-l", "--start-offset", "3", "--topics", "moped/**",
                      "--exclude-topics", "moped/work/**", "moped/plan/*"]))
    old = vars(parse(["replay", "x.mcap", "--rate", "2.5", "--loop", "--start", "3", "--topics", "moped/**",
                      "--exclude-topics", "moped/work/**", "moped/plan/*"]))
    assert new == old
    assert (new["rate"], new["loop"], new["start"], new["topics"], new["exclude_topics"], new["start_paused"]) == \
        (2.5, True, 3.0, ["moped/**"], ["moped/work/**", "moped/plan/*"], False)
    defaults = vars(parse(["replay", "x.mcap"]))
    assert (defaults["rate"], defaults["loop"], defaults["start"], defaults["exclude_topics"]) == (1.0, False, 0.0, [])
    assert vars(parse(["replay", "x.mcap", "--start-paused"]))["start_paused"] is True


def _paused_replay(listener, path, stdin):
    proc = subprocess.Popen([sys.executable, "-m", "launcher.cli", "replay", str(path), "--start-paused",
                             "-r", "4", "--connect", listener.endpoint], cwd=ROOT, stdin=stdin,
                            stderr=subprocess.PIPE, text=True)
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if "paused: press Enter" in line:
            break
    assert any("paused" in line for line in lines), "".join(lines)
    time.sleep(1.0)
    assert listener.counts() == Counter()  # nothing before the go
    return proc, lines


@pytest.mark.parametrize("go", ["enter", "sigusr1"])
def test_start_paused_waits_for_enter_or_sigusr1(tmp_path, listener, go):
    path = ticks(tmp_path / "ticks.mcap", n=8)
    proc, lines = _paused_replay(listener, path, subprocess.PIPE if go == "enter" else subprocess.DEVNULL)
    if go == "enter":
        proc.stdin.write("\n")
        proc.stdin.flush()
    else:
        assert f"kill -USR1 {proc.pid}" in lines[-1]
        proc.send_signal(signal.SIGUSR1)
    rest = proc.stderr.read()
    assert proc.wait(60) == 0, "".join(lines) + rest
    time.sleep(0.3)
    assert listener.payloads("moped/test/tick") == [str(i).encode() for i in range(8)]
    assert "replayed 8 messages" in rest


def test_ctrl_c_while_paused_ends_the_replay_having_sent_nothing(tmp_path, listener):
    proc, _ = _paused_replay(listener, ticks(tmp_path / "ticks.mcap", n=4), subprocess.PIPE)
    proc.send_signal(signal.SIGINT)
    rest = proc.stderr.read()
    assert proc.wait(30) == 0 and "replayed 0 messages" in rest, rest
    assert listener.counts() == Counter()
    proc.stdin.close()


@pytest.mark.parametrize("args, text", [
    (["--start-offset", "-1"], "--start-offset -1.0: must be a number of seconds >= 0"),
    (["--start", "nan"], "--start-offset nan: must be a number of seconds >= 0"),
    (["-r", "0"], "--rate 0.0: must be a positive number"),
    (["--rate", "inf"], "--rate inf: must be a positive number"),
    (["--exclude-topics", "a//b"], "--exclude-topics 'a//b': not a zenoh key expression"),
    (["--topics", "a//b"], "--topics 'a//b': not a zenoh key expression"),
])
def test_bad_replay_flags_are_one_line(args, text):
    done = subprocess.run([sys.executable, "-m", "launcher.cli", "replay", str(SAMPLE), *args, "--connect",
                           "tcp/127.0.0.1:1"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    err = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(err) == 1 and text in err[0], done.stderr
