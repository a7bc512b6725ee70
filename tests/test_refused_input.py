"""Input refused before it costs memory, hangs, or starts a graph for nothing (issue 15), for real: ``moped
detect`` and ``moped launch`` run in subprocesses (python -m launcher.cli), no mocks.

Each command runs with its address space capped (MEMORY_LIMIT), so that a regression fails here instead of
filling the machine, and its peak resident memory (tests/measured.py: the process and the children it waited for,
the graph's stages) is checked where the input was a memory bomb. A refused input gives one line naming it.
"""
from __future__ import annotations

import math
import os
import re
import shutil
import struct
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.detect.camera import Camera, CameraError, load_camera, undistort_points
from launcher.demo import ensure_demo
from measured import run_measured

ROOT = Path(__file__).resolve().parents[1]
INTRINSICS = "700,700,320,240"
MEMORY_LIMIT = 4 << 30  # address space per command: enough for the graph, far below what a bomb needs
LOW_PEAK = 1 << 30  # a refused bomb leaves the peak well under this (about 170 MiB); decoding one takes > 5 GiB
MATRIX = "camera_matrix: {rows: 3, cols: 3, data: [700, 0, 320, 0, 700, 240, 0, 0, 1]}\n"


def moped(*args: str, timeout: float = 120) -> tuple[int, list[str], list[str], int]:
    """``moped ARGS`` run to its end under MEMORY_LIMIT (killed after ``timeout`` s): exit status, stdout
    lines, stderr lines, peak resident bytes of it and the children it waited for."""
    code, out, err, peak = run_measured([sys.executable, "-m", "launcher.cli", *args], MEMORY_LIMIT, timeout,
                                        ROOT)
    return code, out.splitlines(), err.splitlines(), peak


def bomb_png(path: Path, width: int = 10000, height: int = 10000) -> Path:
    """A valid grey PNG of zero rows: ~97 KB on disk, ``width`` x ``height`` pixels once decoded."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    rows = zlib.compress(bytes(width + 1) * height, 9)  # each row: filter byte 0, then zero pixels
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
                     + chunk(b"IDAT", rows) + chunk(b"IEND", b""))
    return path


def good_image() -> Path:
    return sorted(ensure_demo().images.iterdir())[0]


def launch(*args: str) -> tuple[int, list[str], list[str], int]:
    return moped("launch", "--listen", "tcp/127.0.0.1:0", "--json", "--models", str(ensure_demo().models), *args)


def graph_lines(stderr: list[str]) -> list[str]:
    """The stderr lines but the launcher's banner and the source's notice that its frames wait for a stage
    still starting (a loaded machine: seen once with two benchmarks running beside the tests)."""
    return [line for line in stderr if "graph listening on " not in line and not line.rstrip().endswith(": frames wait")]


def refused(result, *words: str) -> str:
    """The one stderr line of a command refused at its start (exit status 2, nothing printed, for a launch no
    graph started); it holds ``words``."""
    rc, out, err, _ = result
    assert rc == 2 and out == [] and len(err) == 1 and err[0].startswith("moped: error: "), (rc, out, err)
    assert all(w in err[0] for w in words), (words, err[0])
    return err[0]


# A: a PNG that declares 10000 x 10000 pixels (97 KB on disk), and raw frames over the cap.

def test_detect_refuses_a_png_declaring_10000x10000_pixels_in_one_line_with_low_peak_memory_and_goes_on(tmp_path):
    bomb = bomb_png(tmp_path / "bomb.png")
    assert bomb.stat().st_size < 120_000
    rc, out, err, peak = moped("detect", "--models", str(ensure_demo().models), "--intrinsics", INTRINSICS,
                               str(bomb), str(good_image()))
    assert rc == 1 and err == [f"moped: error: {bomb}: 10000 x 10000 = 100000000 pixels exceeds "
                               f"extraction.max_pixels=40000000"], (rc, err)
    assert out[0] == f"{good_image()}: Found 3 objects", out
    assert peak < LOW_PEAK, f"peak {peak >> 20} MiB"


def test_launch_drops_a_png_declaring_10000x10000_pixels_at_extraction_with_low_peak_memory_and_goes_on(tmp_path):
    bomb = bomb_png(tmp_path / "a_bomb.png")  # sorted first: the good frame comes after it
    good = Path(shutil.copy(good_image(), tmp_path / "b_good.png"))
    rc, out, err, peak = launch("--intrinsics", INTRINSICS, "--source", f"images:{tmp_path}")
    assert rc == 0 and len(out) == 1 and good.name in out[0] and out[0].count('"model"') == 3, (rc, out, err)
    reason = f"{bomb}: 10000 x 10000 = 100000000 pixels exceeds extraction.max_pixels=40000000"
    assert sorted(graph_lines(err)) == [f"moped[extraction]: frame 0: {reason}",
                                        f"moped[sink]: frame 0 ({bomb}) dropped by extraction: {reason}"], err
    assert peak < LOW_PEAK, f"peak {peak >> 20} MiB"


def test_launch_drops_raw_video_frames_over_the_configured_max_pixels_at_extraction_and_finishes(tmp_path):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 120))
    for i in range(3):
        writer.write(np.full((120, 160, 3), 60 * i, np.uint8))
    writer.release()
    rc, out, err, _ = launch("--intrinsics", INTRINSICS, "--source", f"video:{video}",
                             "--set", "extraction.max_pixels=10000")
    assert rc == 0 and out == [], (rc, out, err)
    reasons = [f"video:{video}#{n}: 160 x 120 = 19200 pixels exceeds extraction.max_pixels=10000" for n in range(3)]
    assert sorted(graph_lines(err)) == sorted(
        [f"moped[extraction]: frame {n}: {r}" for n, r in enumerate(reasons)]
        + [f"moped[sink]: frame {n} (video:{video}#{n}) dropped by extraction: {r}" for n, r in enumerate(reasons)]), err


# B, D: sources that name nothing usable, refused by the launcher before any process starts.

def make_source(tmp_path: Path, case: str) -> str:
    """The --source of each refused case, with its file made in ``tmp_path``."""
    if case == "fifo":
        os.mkfifo(tmp_path / "fifo.png")
        return f"images:{tmp_path / 'fifo.png'}"
    if case == "dev-zero-link":
        (tmp_path / "zero.png").symlink_to("/dev/zero")
        return f"images:{tmp_path / 'zero.png'}"
    if case == "oversized-in-glob":
        shutil.copy(good_image(), tmp_path / "a.png")
        with open(tmp_path / "big.png", "wb") as f:
            f.truncate(257 << 20)  # sparse: no disk used
        return f"images:{tmp_path}/*.png"
    if case == "text-as-video":
        (tmp_path / "text.mp4").write_text("not a video\n")
        return f"video:{tmp_path / 'text.mp4'}"
    return {"no-images": f"images:{tmp_path}/nonexistent", "glob-matching-nothing": f"images:{tmp_path}/*.jpg",
            "dev-zero": "images:/dev/zero", "missing-video": f"video:{tmp_path}/missing.mp4",
            "folder-as-video": f"video:{tmp_path}"}[case]


@pytest.mark.parametrize("case, fault", [
    ("no-images", "no .jpg/.jpeg/.png files"), ("glob-matching-nothing", "no .jpg/.jpeg/.png files"),
    ("dev-zero", "no .jpg/.jpeg/.png files"), ("dev-zero-link", "zero.png: not a regular file"),
    ("fifo", "fifo.png: not a regular file"),
    ("oversized-in-glob", f"big.png: {257 << 20} bytes, over the 256 MiB cap on an image file"),
    ("missing-video", "no such file"), ("folder-as-video", "no such file"),
    ("text-as-video", "cannot open as a video"),
])
def test_launch_refuses_a_source_naming_nothing_usable_in_one_line_before_any_process_starts(tmp_path, case, fault):
    source = make_source(tmp_path, case)
    refused(launch("--intrinsics", INTRINSICS, "--source", source), f"--source {source}: ", fault)


def test_detect_refuses_dev_zero_a_fifo_and_an_oversized_file_in_one_line_each_unread_and_goes_on(tmp_path):
    os.mkfifo(tmp_path / "fifo.png")
    with open(tmp_path / "big.png", "wb") as f:
        f.truncate(257 << 20)
    bad = ["/dev/zero", str(tmp_path / "fifo.png"), str(tmp_path / "big.png")]
    rc, out, err, peak = moped("detect", "--models", str(ensure_demo().models), "--intrinsics", INTRINSICS,
                               *bad, str(good_image()), timeout=60)
    assert rc == 1 and err == [f"moped: error: {bad[0]}: not a regular file",
                               f"moped: error: {bad[1]}: not a regular file",
                               f"moped: error: {bad[2]}: {257 << 20} bytes, over the 256 MiB cap on an image file"], \
        (rc, err)
    assert out[0] == f"{good_image()}: Found 3 objects", out
    assert peak < LOW_PEAK, f"peak {peak >> 20} MiB"


# C: camera files, --intrinsics and camera mappings that OpenCV cannot use.

def dist_line(values: list[str]) -> str:
    return f"distortion_model: plumb_bob\ndistortion_coefficients: {{rows: 1, cols: {len(values)}, " \
           f"data: [{', '.join(values)}]}}\n"


BAD_CAMERAS = {
    "dist3.yaml": (MATRIX + dist_line(["0.01"] * 3),
                   "distortion_coefficients.data has 3 numbers, OpenCV takes 0, 4, 5, 8, 12 or 14"),
    "dist6.yaml": (MATRIX + dist_line(["0.01"] * 6), "distortion_coefficients.data has 6 numbers"),
    "dist15.yaml": (MATRIX + dist_line(["0.01"] * 15), "distortion_coefficients.data has 15 numbers"),
    "dist-nan.yaml": (MATRIX + dist_line(["0.1", ".nan", "0", "0", "0"]), "distortion_coefficients.data[1] is nan"),
    "dist-inf.yaml": (MATRIX + dist_line(["0.1", "0", "0", "0", "-.inf"]), "distortion_coefficients.data[4] is -inf"),
    "fx-nan.yaml": (MATRIX.replace("[700,", "[.nan,"), "camera_matrix: fx is nan, not a finite number"),
    "cy-inf.yaml": (MATRIX.replace("240,", ".inf,"), "camera_matrix: cy is inf, not a finite number"),
}


@pytest.mark.parametrize("name", sorted(BAD_CAMERAS))
def test_camera_file_with_a_distortion_count_opencv_rejects_or_a_nan_or_inf_is_refused_by_detect_and_launch_in_one_line(
        tmp_path, name):
    text, fault = BAD_CAMERAS[name]
    camera = tmp_path / name
    camera.write_text(text)
    models = str(ensure_demo().models)
    for result in (moped("detect", "--models", models, "--camera", str(camera), str(good_image())),
                   launch("--camera", str(camera), "--source", f"images:{good_image()}")):
        refused(result, f"camera file {camera}: {fault}")


@pytest.mark.parametrize("text, fault", [("nan,700,320,240", "fx is nan"), ("700,700,inf,240", "cx is inf")])
def test_intrinsics_with_nan_or_inf_are_refused_by_detect_and_launch_in_one_line(text, fault):
    for result in (moped("detect", "--models", str(ensure_demo().models), "--intrinsics", text, str(good_image())),
                   launch("--intrinsics", text, "--source", f"images:{good_image()}")):
        refused(result, f"--intrinsics '{text}': camera_matrix: {fault}, not a finite number")


@pytest.mark.parametrize("dist, fault", [((0.1, 0.0, 0.0), " has 3 numbers"), ((0.1, math.nan, 0.0, 0.0), "[1] is nan")])
def test_camera_mapping_with_a_bad_distortion_is_refused_naming_the_field(dist, fault):
    with pytest.raises(CameraError, match=r"^camera \{.*\}: " + re.escape(f"distortion_coefficients.data{fault}")):
        Camera.from_dict({"fx": 700, "fy": 700, "cx": 320, "cy": 240, "dist": list(dist)})


@pytest.mark.parametrize("count", [0, 4, 5, 8, 12, 14])
def test_camera_file_with_0_4_5_8_12_or_14_coefficients_loads_and_undistorts(tmp_path, count):
    values = ["-0.1", "0.01"] + ["0.001"] * (count - 2) if count else []
    (tmp_path / "camera.yaml").write_text(MATRIX + (dist_line(values) if count else ""))
    camera = load_camera(tmp_path / "camera.yaml")
    assert len(camera.dist) == count and Camera.from_dict(camera.to_dict()) == camera
    assert np.isfinite(undistort_points(camera, np.array([[100.0, 80.0], [600.0, 400.0]], np.float32))).all()


# E: an image whose name holds glob characters.

def test_launch_reads_an_image_named_with_brackets_as_that_file_not_as_a_glob(tmp_path):
    images = sorted(ensure_demo().images.iterdir())
    named = Path(shutil.copy(images[0], tmp_path / "shot[1].png"))
    shutil.copy(images[1], tmp_path / "shot1.png")  # what the name matches as a glob
    rc, out, err, _ = launch("--intrinsics", INTRINSICS, "--source", f"images:{named}")
    assert rc == 0 and len(out) == 1 and f'"image": "{named}"' in out[0] and out[0].count('"model"') == 3, \
        (rc, out, err)
    assert graph_lines(err) == [], err
