"""``moped model build box|cylinder|sfm``, ``moped model show`` and ``moped model export``."""
from __future__ import annotations

import argparse
from pathlib import Path

from common.detect.features import ImageError, read_image
from common.models.database import write_native_model, write_xml_model
from launcher.cli import fail, load_models_or_fail


def numbers(text: str, count: int, what: str) -> tuple[float, ...]:
    """``"a,b,c"`` as ``count`` positive floats, or a one-line error naming ``what``."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count or min(values) <= 0:
        fail(f"{what} '{text}': expected {count} positive numbers separated by commas")
    return values


def report(model, out: Path, detail: str) -> None:
    size = " x ".join(f"{v:.3f}" for v in model.bbox[1] - model.bbox[0])
    print(f"{model.name}: {len(model.points)} features, {detail} {size} m -> {out}")


def cmd_build_box(args) -> int:
    from common.detect.geometry import BOX_FACE_NAMES
    from common.models.builders import build_box_model
    paths = args.faces.split(",")
    if len(paths) != 6:
        fail(f"--faces '{args.faces}': expected six images FRONT,BACK,LEFT,RIGHT,TOP,BOTTOM ('-' for none)")
    try:
        faces = {name: None if p.strip() == "-" else read_image(p.strip()) for name, p in zip(BOX_FACE_NAMES, paths)}
        model = build_box_model(faces, numbers(args.size, 3, "--size"), args.name)
    except (ImageError, ValueError) as exc:
        fail(str(exc))
    report(model, write_native_model(model, args.out), "box")
    return 0


def cmd_build_cylinder(args) -> int:
    from common.models.builders import build_cylinder_model
    try:
        model = build_cylinder_model(read_image(args.label), args.radius, args.height, args.name)
    except (ImageError, ValueError) as exc:
        fail(str(exc))
    report(model, write_native_model(model, args.out), "can")
    return 0


def cmd_build_sfm(args) -> int:
    from common.detect.camera import load_camera, parse_intrinsics
    from common.models.sfm import build_sfm_model
    try:
        camera = load_camera(args.camera) if args.camera else (parse_intrinsics(args.intrinsics) if args.intrinsics
                                                                else None)
        result = build_sfm_model(args.photos, args.name, args.scale_length, args.marker, camera, args.masks,
                                 scale_points=args.scale_points)
    except ValueError as exc:  # SfmError, CameraError, ImageError, or a COLMAP check on an unreadable photo
        fail(str(exc))
    report(result.model, write_native_model(result.model, args.out),
           f"{len(result.poses)} photos, focal {result.focal:.1f} px, scale {result.scale:.5g} m per unit, box")
    write_sfm_preview(result, Path(args.photos), Path(args.preview or Path(args.out) / f"{args.name}.preview.png"))
    return 0


def write_sfm_preview(result, photo_dir: Path, path: Path, count: int = 4) -> None:
    """The model drawn into ``count`` of its photos, spread round the object (``model_preview``)."""
    import cv2
    from common.scenes.overlay import model_preview
    names = sorted(result.poses)
    picked = [names[round(i * len(names) / count)] for i in range(min(count, len(names)))]
    photos = [(n, read_image(str(photo_dir / n)), *result.poses[n]) for n in picked]
    if not cv2.imwrite(str(path), model_preview(photos, result.model, result.camera)):
        fail(f"{path}: cannot write the preview image (unknown extension or folder)")
    print(f"preview: the model's points and box in {len(picked)} of its photos -> {path}")


def find_model(models: str, name: str):
    db = load_models_or_fail(models)
    if name not in db.names:
        fail(f"model database {models}: no model named '{name}' (has {', '.join(db.names) or 'none'})")
    return db.models[db.index(name)]


def cmd_show(args) -> int:
    import cv2
    from common.scenes.render import model_views
    model = find_model(args.models, args.name)
    if not cv2.imwrite(args.out, model_views(model.points, model.bbox, model.name)):
        fail(f"{args.out}: cannot write the image (unknown extension or folder)")
    size = " x ".join(f"{v:.3f}" for v in model.bbox[1] - model.bbox[0])
    print(f"{model.name}: {len(model.points)} points, box {size} m" + (f"; {model.source}" if model.source else "")
          + f" -> {args.out}")
    return 0


def cmd_export(args) -> int:
    model = find_model(args.models, args.name)
    out = args.out or f"{model.name}.moped.xml"
    try:
        write_xml_model(model, out)
    except OSError as exc:
        fail(f"{out}: {exc.strerror or exc}")
    print(f"{model.name}: {len(model.points)} features -> {out}")
    return 0


def add_model_commands(model: argparse._SubParsersAction, build: argparse._SubParsersAction) -> None:
    p = build.add_parser("box", help="a box from images of its six faces (see the README's box net)")
    p.add_argument("--faces", required=True, metavar="FRONT,BACK,LEFT,RIGHT,TOP,BOTTOM",
                   help="six face images, '-' for a face without one")
    p.add_argument("--size", required=True, metavar="W,H,D", help="box width, height, depth in metres")
    p.add_argument("--name", required=True)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_build_box)

    p = build.add_parser("cylinder", help="a can from its unrolled label")
    p.add_argument("--label", required=True, help="the label image, its width spanning the circumference")
    p.add_argument("--radius", type=float, required=True, help="metres")
    p.add_argument("--height", type=float, required=True, help="metres (the label's height)")
    p.add_argument("--name", required=True)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_build_cylinder)

    p = build.add_parser("sfm", help="any textured object from 20-60 photos around it (structure from motion)")
    p.add_argument("photos", metavar="PHOTOS_DIR")
    p.add_argument("--name", required=True)
    p.add_argument("--out", required=True)
    scale = p.add_mutually_exclusive_group(required=True)
    scale.add_argument("--scale-length", type=float, metavar="METRES",
                       help="true length of the object's longest bounding-box edge")
    scale.add_argument("--marker", metavar="DICT:SIDE",
                       help="ArUco markers beside the object, e.g. DICT_4X4_50:0.05 (black side in metres)")
    scale.add_argument("--scale-points", metavar="PHOTO:X1,Y1:X2,Y2:METRES",
                       help="two pixels on the object in one of the photos (as an image viewer shows them) and "
                            "their true distance, e.g. photo_03.jpg:412,230:705,241:0.15 (say, the two ends of "
                            "an edge seen square-on)")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--camera", help="ROS camera_info YAML of the camera that took the photos (else EXIF "
                                      "or self-calibration)")
    cam.add_argument("--intrinsics", help="fx,fy,cx,cy of that camera (no distortion)")
    p.add_argument("--masks", metavar="MASKS_DIR", help="a mask per photo (PHOTO.png or STEM.png, non-zero on the "
                                                        "object): features elsewhere are not used")
    p.add_argument("--preview", metavar="PNG", help="where to draw the model into four of its photos "
                                                    "(default OUT/NAME.preview.png)")
    p.set_defaults(func=cmd_build_sfm)

    p = model.add_parser("show", help="draw a model's points from four viewpoints into an image")
    p.add_argument("name")
    p.add_argument("--models", required=True, help="folder of model files")
    p.add_argument("--out", required=True, help="image file (.png)")
    p.set_defaults(func=cmd_show)

    p = model.add_parser("export", help="write a model in another format")
    p.add_argument("name")
    p.add_argument("--models", required=True, help="folder of model files")
    p.add_argument("--format", choices=("moped-xml",), default="moped-xml",
                   help="moped-xml: the original MOPED's XML")
    p.add_argument("--out", help="output file (default NAME.moped.xml)")
    p.set_defaults(func=cmd_export)
