"""Files that must be refused, and failures that must not pass for success (issue 15), through the real CLI
(``python -m launcher.cli`` in a subprocess): each ends with exit code != 0 and one line naming the file and
the fault, never a traceback; a recording whose disk fills stops the graph and keeps what it wrote."""
import copy
import re
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from common.recording.mcap_file import MSGPACK, RAW, RecordingError, RecordingReader
from launcher.demo import ensure_demo
from launcher.graph import DEFAULT_DATAFLOW
from measured import run_measured
from test_recording import DEMO_CAMERA, SAMPLE, many_demo_frames

ROOT = Path(__file__).resolve().parents[1]


def moped(*args, preexec_fn=None, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "launcher.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, preexec_fn=preexec_fn)


def one_error_line(done: subprocess.CompletedProcess) -> str:
    """The run's one error line; it failed, and said nothing else on stderr but the launcher's own notes."""
    errors = [line for line in done.stderr.splitlines() if not line.startswith(("moped: graph listening",
                                                                                "moped: embedded demo"))]
    assert done.returncode == 2 and len(errors) == 1 and errors[0].startswith("moped: error: "), done.stderr
    return errors[0]


@pytest.mark.parametrize("content", [b"", b"topic,count\nframes,3\n"], ids=["empty", "text"])
def test_trace_info_of_an_empty_or_non_mcap_file_fails_in_one_line_saying_bad_magic(tmp_path, content):
    path = tmp_path / "run.mcap"
    path.write_bytes(content)
    done = moped("trace", "info", path)
    assert done.stdout == "" and f"recording {path}: not an mcap file (bad magic)" in one_error_line(done)
    assert done.stderr.count("\n") == 1


def test_trace_info_into_a_closed_pipe_exits_141_without_a_word():
    proc = subprocess.Popen([sys.executable, "-m", "launcher.cli", "trace", "info", str(SAMPLE)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first write, as with `| head -1` that has its line
    assert proc.wait(60) == 141 and proc.stderr.read() == b""
    proc.stderr.close()


@pytest.mark.parametrize("text, line", [("robot:secret-pw \n", 1), ("robot:ok\nrobot: secret-pw\n", 2),
                                        (" robot:secret-pw\n", 1), ("robot:secret-pw\t\n", 1)])
def test_credentials_with_whitespace_around_user_or_password_are_refused_naming_the_line_not_the_password(
        tmp_path, text, line):
    path = tmp_path / "graph.credentials"
    path.write_text(text)
    path.chmod(0o600)
    error = one_error_line(moped("launch", "--listen", "tcp/127.0.0.1:0", "--credentials", path))
    assert f"credentials {path}: line {line}: " in error and "whitespace" in error and "secret-pw" not in error


def _node(doc, node_id):
    return next(n for n in doc["nodes"] if n["id"] == node_id)


@pytest.mark.parametrize("edit, key", [
    (lambda d: d.update(models=5), "'models' must be a string"),
    (lambda d: d.update(camera=[1, 2]), "'camera' must be a string"),
    (lambda d: d["zenoh"].update(listen=7450), "zenoh: 'listen' must be a string"),
    (lambda d: d["zenoh"].update(prefix="moped/*/"), "zenoh: 'prefix' 'moped/*/' is not a zenoh key prefix"),
    (lambda d: d["zenoh"].update(prefix="$moped/"), "zenoh: 'prefix' '$moped/' is not a zenoh key prefix"),
    (lambda d: d["zenoh"].update(prefix="moped#/"), "zenoh: 'prefix' 'moped#/' is not a zenoh key prefix"),
    (lambda d: d["zenoh"].update(prefix="moped?/"), "zenoh: 'prefix' 'moped?/' is not a zenoh key prefix"),
    (lambda d: _node(d, "source").update(timeout_s=float("nan")), "nodes[0] (source): 'timeout_s' must be a finite"),
    (lambda d: _node(d, "coarse").update(timeout_s=float("inf")), "nodes[4] (coarse): 'timeout_s' must be a finite"),
    (lambda d: _node(d, "fine").update(timeout_s=-1), "nodes[6] (fine): 'timeout_s' must be a finite"),
    (lambda d: _node(d, "filtering")["outputs"].append({"a": 1}), "nodes[7] (filtering): 'inputs' must be a mapping"),
    (lambda d: d["config"].update(seed=float("inf")), "configuration key 'seed' expects int"),
], ids=["models-int", "camera-list", "listen-int", "prefix-star", "prefix-dollar", "prefix-hash",
        "prefix-question", "timeout-nan", "timeout-inf", "timeout-negative", "outputs-mapping", "seed-inf"])
def test_dataflow_values_of_the_wrong_type_are_refused_in_one_line_before_any_process_starts(tmp_path, edit, key):
    doc = yaml.safe_load(DEFAULT_DATAFLOW.read_text())
    edit(doc)
    flow = tmp_path / "flow.yaml"
    flow.write_text(yaml.safe_dump(copy.deepcopy(doc)))
    done = moped("launch", flow, "--listen", "tcp/127.0.0.1:0")
    error = one_error_line(done)
    assert error.startswith(f"moped: error: {flow}: ") and key in error, error
    assert "graph listening" not in done.stderr  # refused before the router, let alone a stage, started


def _alias_bomb(levels: int = 9) -> str:
    """YAML of nested aliases ("billion laughs"): ``levels`` lists of nine, 9**levels strings when expanded."""
    lists = ['&a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lists += [f"&a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, levels)]
    return "[" + ", ".join(lists) + "]"


@pytest.mark.parametrize("which", ["dataflow", "camera"])
def test_a_yaml_alias_bomb_is_refused_in_one_line_in_bounded_memory(tmp_path, which):
    bomb = tmp_path / f"{which}.yaml"
    if which == "dataflow":  # where it went past 3 GB: the config error printed the value
        bomb.write_text(DEFAULT_DATAFLOW.read_text().replace("  seed: 0",
                                                             f"  seed: 0\n  matching: {{k: {_alias_bomb()}}}"))
        args = ["launch", bomb, "--listen", "tcp/127.0.0.1:0"]
    else:
        bomb.write_text(f"image_width: 640\nimage_height: 480\n"
                        f"camera_matrix: {{rows: 3, cols: 3, data: {_alias_bomb()}}}\n")
        args = ["launch", "--listen", "tcp/127.0.0.1:0", "--camera", bomb, "--models", ensure_demo().models,
                "--source", f"mcap:{SAMPLE}"]
    code, out, err, peak = run_measured([sys.executable, "-m", "launcher.cli", *args], 2 << 30, 120, ROOT)
    done = subprocess.CompletedProcess(args, code, out, err)  # unfixed: a MemoryError rather than 3 GB and more
    error = one_error_line(done)
    assert f"{bomb}: not valid YAML (alias *a0 on line " in error and "aliases are not allowed" in error, error
    assert peak < 200 << 20, f"peak {peak >> 20} MiB"


def test_launch_from_a_recording_with_a_corrupt_middle_chunk_fails_in_one_line_before_any_process_starts(tmp_path):
    with open(SAMPLE, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 2
    k = len(chunks) // 2  # a chunk after the first: the frames before it are sound
    data = bytearray(SAMPLE.read_bytes())
    middle = chunks[k].chunk_start_offset + chunks[k].chunk_length // 2
    data[middle:middle + 16] = bytes(b ^ 0xFF for b in data[middle:middle + 16])
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(data))
    frames_before = []
    with pytest.raises(RecordingError, match=f"corrupt chunk {k + 1} "):
        for rec in RecordingReader(corrupt):
            frames_before += [rec] if rec.schema == "moped/Frame" else []
    assert frames_before  # the first chunk is sound and holds frames: only reading on finds the fault
    done = moped("launch", "--listen", "tcp/127.0.0.1:0", "--source", f"mcap:{corrupt}", "--models",
                 ensure_demo().models, *DEMO_CAMERA)
    assert f"recording {corrupt}: corrupt chunk {k + 1} " in one_error_line(done)
    assert done.stderr.count("\n") == 1 and done.stdout == ""


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_launch_record_onto_a_full_device_fails_in_one_line_before_any_stage_starts():
    done = moped("launch", "--listen", "tcp/127.0.0.1:0", "--record", "/dev/full")
    assert "recording /dev/full: No space left on device" in one_error_line(done)
    assert done.stdout == ""  # no frame went through: the stages never started


def _file_size_limit(size: int):
    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))
    return limit


def test_a_disk_filling_mid_run_stops_the_graph_in_one_line_and_the_file_keeps_every_message_counted(tmp_path):
    """The file may grow to 4 MiB (the disk is full after that): a few chunks of a 104-frame run's ~70 MB.
    The limit (RLIMIT_FSIZE) caps shared-memory segments as well, which a full disk does not: shared memory
    is off here (test_a_graph_without_shared_memory_sends_its_large_messages_as_bytes covers that case)."""
    demo = ensure_demo()
    frames = many_demo_frames(tmp_path / "frames", 13)
    out = tmp_path / "run.mcap"
    done = moped("launch", "--listen", "tcp/127.0.0.1:0", "--json", "--source", f"images:{frames}", "--models",
                 demo.models, *DEMO_CAMERA, "--record", out, "--shared-memory", "off",
                 preexec_fn=_file_size_limit(4 << 20), timeout=300)
    error = one_error_line(done)
    kept = re.fullmatch(rf"moped: error: recording {re.escape(str(out))}: File too large; the file keeps the "
                        rf"first (\d+) messages", error)
    assert kept, error
    reader = RecordingReader(out)
    dataflow = [r for r in reader if r.encoding in (MSGPACK, RAW)]
    assert reader.truncated and len(dataflow) == int(kept[1]) > 0
    assert len(done.stdout.splitlines()) < 104  # the graph stopped rather than run on unrecorded
