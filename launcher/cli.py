"""The ``moped`` command: detect, model, bench (and the graph's launch/worker, see launcher.graph)."""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from pathlib import Path
from typing import NoReturn

from common.detect.camera import Camera, CameraError, load_camera, parse_intrinsics
from common.detect.config import ConfigError, DetectorConfig, MATCHER_MODES, parse_set_options
from common.detect.features import ImageError, read_image
from common.models.database import ModelError, load_database, read_model, write_native_model
from common.detect.pipeline import Detector, format_result


# Modules that add their own subcommands: add_commands(subparsers) for top-level commands,
# add_model_commands(model_subparsers, build_subparsers) for `moped model ...` and `moped model build ...`.
COMMAND_MODULES = ("launcher.graph", "launcher.recording", "launcher.ros2", "launcher.model_tools", "bench.cli")


def fail(message: str) -> NoReturn:
    print(f"moped: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def add_detector_options(p: argparse.ArgumentParser, models_required: bool = True) -> None:
    """Options shared by ``detect`` and ``launch``: models, camera, seed, matcher, --set overrides."""
    p.add_argument("--models", required=models_required, help="folder of model files (the database)")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--camera", help="ROS camera_info YAML file")
    cam.add_argument("--intrinsics", help="fx,fy,cx,cy (no distortion)")
    add_rectified_option(p)
    p.add_argument("--seed", type=int, default=None, help="RANSAC seed (default 0)")
    p.add_argument("--matcher", choices=MATCHER_MODES, default=None, help="matching mode (default moped)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one configuration value, e.g. --set matching.k=30")


def add_connect_options(p: argparse.ArgumentParser) -> None:
    """How a command run beside a graph (``worker``, ``record``, ``replay``) reaches it."""
    from stages.node import CONNECT_WAIT_S
    p.add_argument("--connect", default="tcp/127.0.0.1:7450", help="the graph's router endpoint")
    p.add_argument("--credentials", metavar="FILE", help="log in as this file's first user (the graph's file)")
    p.add_argument("--connect-wait", type=float, default=CONNECT_WAIT_S, metavar="S",
                   help=f"keep trying to reach the graph for S seconds, with back-off (default {CONNECT_WAIT_S:g})")


def add_rectified_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rectified", action="store_true",
                   help="the images are the rectified stream (ROS's image_rect): the --camera file's projection "
                        "matrix P applies, no distortion (as the key rectified: true in the file)")


def camera_from_args(args) -> Camera | None:
    rectified = getattr(args, "rectified", False)
    if rectified and args.intrinsics:
        fail("--rectified applies to a --camera file (its projection matrix), not to --intrinsics")
    try:
        if args.camera:
            return load_camera(args.camera, rectified=rectified or None)
        if args.intrinsics:
            return parse_intrinsics(args.intrinsics)
    except CameraError as exc:
        fail(str(exc))
    return None


def config_from_args(args, base: DetectorConfig = DetectorConfig()) -> DetectorConfig:
    overrides: dict = parse_set_options(args.set)
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.matcher is not None:
        overrides["matching.mode"] = args.matcher
    try:
        return base.with_overrides(overrides)
    except ConfigError as exc:
        fail(str(exc))


def load_models_or_fail(path: str):
    try:
        db, errors = load_database(path)
    except ModelError as exc:
        fail(str(exc))
    for line in errors:
        print(f"moped: warning: {line}", file=sys.stderr)
    if not db.models:
        fail(f"model database {path}: no loadable models")
    return db


def cmd_detect(args) -> int:
    camera = camera_from_args(args)
    if camera is None:
        fail("detect needs --camera or --intrinsics")
    config = config_from_args(args)
    detector = Detector(load_models_or_fail(args.models), camera, config)
    if args.overlay:
        from common.scenes.overlay import draw_detections
        Path(args.overlay).mkdir(parents=True, exist_ok=True)
    viewer = start_viewer(args)
    status = 0
    for frame_id, path in enumerate(args.images):
        stamp_ns = time.time_ns()
        try:
            image = read_image(path, config.extraction.max_pixels)
            result = detector.detect(image)
        except ImageError as exc:
            print(f"moped: error: {exc}", file=sys.stderr)
            status = 1
            continue
        print(format_result(path, result.objects, result.timings_ms, result.latency_ms, args.json), flush=True)
        if viewer is not None:
            from stages.viewer import show_result
            show_result(viewer, frame_id, path, image, result, {m.name: m for m in detector.db.models}, camera,
                        stamp_ns)
        if args.overlay:
            import cv2
            out = Path(args.overlay) / (Path(path).stem + ".png")
            cv2.imwrite(str(out), draw_detections(image, result.objects, detector.db, camera))
    if viewer is not None:
        viewer.stop(linger_s=1.0)
    return status


def start_viewer(args):
    """``--foxglove``: the Foxglove WebSocket server (stages.viewer), once a client watches when
    ``--foxglove-wait`` says so; None without the flag."""
    from launcher.graph import foxglove_address
    address = foxglove_address(args)
    if address is None:
        return None
    from stages.viewer import FoxgloveServer
    server = FoxgloveServer(address)
    print(f"moped: Foxglove live view on {server.url}", file=sys.stderr, flush=True)
    if args.foxglove_wait > 0 and not server.wait_watched(args.foxglove_wait):
        print("moped: no Foxglove client subscribed: detecting anyway", file=sys.stderr, flush=True)
    return server


def cmd_model_import(args) -> int:
    status = 0
    for path in args.files:
        try:
            model = read_model(path)
        except ModelError as exc:
            print(f"moped: error: {exc}", file=sys.stderr)
            status = 1
            continue
        out = write_native_model(model, args.out)
        print(f"{model.name}: {len(model.points)} features -> {out}")
    return status


def cmd_model_list(args) -> int:
    db = load_models_or_fail(args.dir)
    print(f"{'model':<20} {'features':>9} {'bytes':>10}")
    for m in db.models:
        print(f"{m.name:<20} {len(m.points):>9} {m.nbytes:>10}")
    print(f"{len(db.models)} models, {len(db.descriptors)} features, {sum(m.nbytes for m in db.models)} bytes")
    return 0


def cmd_model_build_planar(args) -> int:
    from common.models.builders import build_planar_model
    try:
        image = read_image(args.image)
        model = build_planar_model(image, args.width, args.name)
    except (ImageError, ValueError) as exc:
        fail(str(exc))
    out = write_native_model(model, args.out)
    w, h = model.bbox[1, :2] - model.bbox[0, :2]
    print(f"{model.name}: {len(model.points)} features, card {w:.3f} x {h:.3f} m -> {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="moped", description="MOPED object recognition and pose estimation")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("detect", help="detect objects in images, in one process")
    add_detector_options(p)
    p.add_argument("--json", action="store_true", help="one JSON object per line per image")
    p.add_argument("--overlay", metavar="DIR", help="write each image with the detections drawn")
    from launcher.graph import add_foxglove_options
    add_foxglove_options(p, "each image's result as it is detected")
    p.add_argument("--foxglove-wait", type=float, default=0.0, metavar="S",
                   help="with --foxglove: start once a Foxglove client subscribes (at most S seconds)")
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.set_defaults(func=cmd_detect)

    model = sub.add_parser("model", help="model database tools").add_subparsers(dest="model_command", required=True)
    p = model.add_parser("import", help="convert model files (MOPED XML) to the native format")
    p.add_argument("files", nargs="+")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_model_import)
    p = model.add_parser("list", help="list the models in a database folder")
    p.add_argument("dir")
    p.set_defaults(func=cmd_model_list)
    build = model.add_parser("build", help="build a model").add_subparsers(dest="shape", required=True)
    p = build.add_parser("planar", help="a flat card whose front face is an image")
    p.add_argument("--image", required=True)
    p.add_argument("--width", type=float, required=True, help="card width in metres")
    p.add_argument("--name", required=True)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_model_build_planar)

    for name in COMMAND_MODULES:
        module = importlib.import_module(name)
        if hasattr(module, "add_commands"):
            module.add_commands(sub)
        if hasattr(module, "add_model_commands"):
            module.add_model_commands(model, build)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        status = args.func(args) or 0
        sys.stdout.flush()  # here, not at exit: a closed pipe must raise where it is caught
        return status
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # stdout's reader went away (``moped trace info FILE | head -1``): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so that the exit's flush cannot fail
        return 141  # 128 + SIGPIPE, as a shell reports a process killed by it


if __name__ == "__main__":
    raise SystemExit(main())
