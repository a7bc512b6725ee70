"""The model database: 3D object models made of points with SIFT descriptors.

A model is a set of 3D points in its own frame (metres), each with a 128-byte SIFT descriptor (uint8,
OpenCV's scale: the L2-normalised descriptor times 512, saturated), a name and a bounding box.
A folder of model files is a database. Two file formats are read:

- ``*.moped.npz``: the native format (uncompressed numpy arrays, loads in milliseconds);
- ``*.moped.xml``: the original MOPED's XML (``<Model name=...><Points><Point p3d=... desc=...>``).
"""
from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.detect.geometry import box_corners, resized_to_source

NATIVE_SUFFIX = ".moped.npz"
XML_SUFFIX = ".moped.xml"
FORMAT_VERSION = 1
DESCRIPTOR_SCALE = 512.0


class ModelError(ValueError):
    """A model file that cannot be read; the message names the file and the fault."""


FACE_MAX_SIDE = 256  # px: a face is kept this small (its appearance decides only where it is seen small)


@dataclass
class Face:
    """A flat, printed side of a model: ``image`` (H, W) uint8 grayscale, and ``to_model`` (3, 3) float64
    taking a face pixel (u, v, 1) (OpenCV's convention: pixel centres at integers) to its model point
    (columns: the model-frame step of one pixel along u, along v, and the point of pixel (0, 0))."""
    image: np.ndarray
    to_model: np.ndarray

    def __post_init__(self):
        self.image = np.ascontiguousarray(self.image, dtype=np.uint8)
        self.to_model = np.asarray(self.to_model, dtype=np.float64)
        if self.image.ndim != 2 or min(self.image.shape) < 8:
            raise ValueError(f"a face image must be (H, W) grayscale, at least 8 px a side, got {self.image.shape}")
        if self.to_model.shape != (3, 3) or not np.all(np.isfinite(self.to_model)) \
                or np.linalg.norm(np.cross(self.to_model[:, 0], self.to_model[:, 1])) <= 0:
            raise ValueError("a face's to_model must be a finite (3, 3) mapping onto a plane")

    @property
    def normal(self) -> np.ndarray:
        """The face's outward normal (the side its image is seen from: u right, v down, looking along +n)."""
        n = np.cross(self.to_model[:, 0], self.to_model[:, 1])
        return -n / np.linalg.norm(n)

    def contains(self, points: np.ndarray, tolerance: float) -> bool:
        """Whether every model point (N, 3) lies within ``tolerance`` metres of the face's plane."""
        d = (np.asarray(points, np.float64) - self.to_model[:, 2]) @ self.normal
        return bool(len(d)) and float(np.max(np.abs(d))) <= tolerance

    @classmethod
    def shrunk(cls, image: np.ndarray, to_model: np.ndarray, max_side: int = FACE_MAX_SIDE) -> "Face":
        """The face of ``image`` (grayscale) and its mapping, area-averaged to at most ``max_side`` px."""
        f = min(1.0, max_side / max(image.shape[:2]))
        if f >= 1.0:
            return cls(image, to_model)
        import cv2
        small = cv2.resize(image, (max(8, round(image.shape[1] * f)), max(8, round(image.shape[0] * f))),
                           interpolation=cv2.INTER_AREA)
        return cls(small, np.asarray(to_model, np.float64) @ resized_to_source(small.shape, image.shape))


@dataclass
class Model:
    """One object model: ``points`` (N, 3) float32 metres, ``descriptors`` (N, 128) uint8; ``source``
    says how it was made (photos, camera, scale) when a builder knows more than the arrays show;
    ``normals`` (N, 3) float32, each point's outward surface normal where the builder knows it, zero where
    it does not (the original's XML models, SfM): a point is seen only from the side its normal points to;
    ``faces``, its flat printed sides where the builder has their images (the planar builder's card): what
    tells a plane's two poses apart when its keypoints cannot (``detect.appearance``)."""
    name: str
    points: np.ndarray
    descriptors: np.ndarray
    bbox: np.ndarray = None  # (2, 3): min corner, max corner
    source: str = ""
    normals: np.ndarray = None
    faces: list[Face] = field(default_factory=list)

    def __post_init__(self):
        self.points = np.ascontiguousarray(self.points, dtype=np.float32).reshape(-1, 3)
        self.descriptors = np.ascontiguousarray(self.descriptors, dtype=np.uint8).reshape(-1, 128)
        if len(self.points) != len(self.descriptors):
            raise ValueError(f"model {self.name}: {len(self.points)} points but {len(self.descriptors)} descriptors")
        self.normals = (np.zeros_like(self.points) if self.normals is None
                        else np.ascontiguousarray(self.normals, dtype=np.float32).reshape(-1, 3))
        if len(self.normals) != len(self.points):
            raise ValueError(f"model {self.name}: {len(self.points)} points but {len(self.normals)} normals")
        if self.bbox is None:
            self.bbox = (np.stack([self.points.min(0), self.points.max(0)]) if len(self.points)
                         else np.zeros((2, 3), np.float32))
        self.bbox = np.asarray(self.bbox, dtype=np.float32).reshape(2, 3)

    @property
    def nbytes(self) -> int:
        return (self.points.nbytes + self.descriptors.nbytes + self.bbox.nbytes + self.normals.nbytes
                + sum(f.image.nbytes + f.to_model.nbytes for f in self.faces))

    @property
    def has_normals(self) -> bool:
        return bool(np.any(self.normals))

    def bbox_corners(self) -> np.ndarray:
        """The eight corners (8, 3) of the bounding box (``box_corners``), float32."""
        return box_corners(self.bbox)


def descriptors_to_uint8(desc: np.ndarray) -> np.ndarray:
    """The XML format's unit-norm float descriptors to OpenCV's uint8 storage (x 512, saturated).

    Rows with components above 1 (another scale) are L2-normalised first.
    """
    desc = np.asarray(desc, dtype=np.float32)
    big = desc.max(axis=1) > 1.0
    if big.any():
        desc = desc.copy()
        desc[big] /= np.linalg.norm(desc[big], axis=1, keepdims=True)
    return np.clip(np.rint(desc * DESCRIPTOR_SCALE), 0, 255).astype(np.uint8)


def normalized_descriptors(desc: np.ndarray) -> np.ndarray:
    """uint8 (or float) descriptors as L2-normalised float32 rows, the space all matchers work in."""
    out = np.asarray(desc, dtype=np.float32)
    norms = np.linalg.norm(out, axis=1, keepdims=True)
    norms[norms == 0] = 1.0
    return out / norms


def read_xml_model(path: str | Path) -> Model:
    """Parse the original MOPED XML format."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ModelError(f"model file {path}: {exc.strerror or exc}") from None
    if b"<!DOCTYPE" in data or b"<!ENTITY" in data:  # entities need a DTD: refusing it stops expansion attacks
        raise ModelError(f"model file {path}: DTD or entity declarations are not allowed")
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise ModelError(f"model file {path}: not well-formed XML ({exc})") from None
    if root.tag != "Model" or not root.get("name"):
        raise ModelError(f"model file {path}: root element must be <Model name=...>")
    points, descs = [], []
    for i, point in enumerate(root.iter("Point")):
        try:
            xyz = np.array(point.get("p3d", "").split(), dtype=np.float32)
            desc = np.array(point.get("desc", "").split(), dtype=np.float32)
        except ValueError:
            raise ModelError(f"model file {path}: Point {i} has non-numeric p3d or desc") from None
        if xyz.shape != (3,) or desc.shape != (128,):
            raise ModelError(f"model file {path}: Point {i} needs 3 p3d and 128 desc values, "
                             f"has {xyz.size} and {desc.size}")
        if not (np.isfinite(xyz).all() and np.isfinite(desc).all()):
            raise ModelError(f"model file {path}: Point {i} has non-finite values")
        points.append(xyz)
        descs.append(desc)
    if not points:
        raise ModelError(f"model file {path}: no <Point> elements")
    return Model(root.get("name"), np.stack(points), descriptors_to_uint8(np.stack(descs)))


def write_xml_model(model: Model, path: str | Path) -> None:
    """Write the original MOPED XML format (descriptors as floats, uint8 / 512: reading them back is exact)."""
    root = ET.Element("Model", name=model.name, version="moped-flow")
    pts = ET.SubElement(root, "Points")
    for xyz, desc in zip(model.points, model.descriptors.astype(np.float64) / DESCRIPTOR_SCALE):
        ET.SubElement(pts, "Point", p3d=" ".join(f"{v:.6f}" for v in xyz), nviews="0", avg_err="0",
                      color="0 0 0", desc_type="SIFT", desc=" ".join(f"{v:.6f}" for v in desc))
    ET.ElementTree(root).write(path, encoding="unicode")


def write_native_model(model: Model, directory: str | Path) -> Path:
    """Save ``model`` as ``DIR/NAME.moped.npz`` and return the path."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{model.name}{NATIVE_SUFFIX}"
    with open(path, "wb") as f:
        np.savez(f, format_version=np.int32(FORMAT_VERSION), name=np.array(model.name),
                 points=model.points, descriptors=model.descriptors, bbox=model.bbox,
                 **({"source": np.array(model.source)} if model.source else {}),
                 **({"normals": model.normals} if model.has_normals else {}),
                 **{f"face{i}_{part}": getattr(face, part) for i, face in enumerate(model.faces)
                    for part in ("image", "to_model")})
    return path


def read_native_model(path: str | Path) -> Model:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            version = int(data["format_version"])
            if version != FORMAT_VERSION:
                raise ModelError(f"model file {path}: format version {version}, expected {FORMAT_VERSION}")
            arrays = {k: data[k] for k in ("name", "points", "descriptors", "bbox")}
            source = str(data["source"]) if "source" in data.files else ""
            normals = data["normals"] if "normals" in data.files else None
            faces = [(data[f"face{i}_image"], data[f"face{i}_to_model"])
                     for i in range(sum(k.endswith("_image") and k.startswith("face") for k in data.files))]
    except ModelError:
        raise
    except KeyError as exc:
        raise ModelError(f"model file {path}: missing array {exc}") from None
    except Exception as exc:  # zip, npy header or pickle refusal: all mean a malformed file
        raise ModelError(f"model file {path}: not a native model ({type(exc).__name__}: {exc})") from None
    try:
        if arrays["descriptors"].dtype != np.uint8 or arrays["descriptors"].ndim != 2 \
                or arrays["descriptors"].shape[1] != 128:
            raise ValueError(f"descriptors must be (N, 128) uint8, got {arrays['descriptors'].shape} "
                             f"{arrays['descriptors'].dtype}")
        points = arrays["points"]
        if points.dtype.kind not in "fiu" or points.ndim != 2 or points.shape[1] != 3 \
                or not np.all(np.isfinite(points)):
            raise ValueError(f"points must be (N, 3) finite numbers, got {points.shape} {points.dtype}")
        if normals is not None and (normals.dtype.kind != "f" or normals.shape != points.shape
                                    or not np.all(np.isfinite(normals))):
            raise ValueError(f"normals must be finite numbers shaped like the points {points.shape}, got "
                             f"{normals.shape} {normals.dtype}")
        faces = [read_face(i, image, to_model) for i, (image, to_model) in enumerate(faces)]
        return Model(str(arrays["name"]), arrays["points"], arrays["descriptors"], arrays["bbox"], source, normals,
                     faces)
    except ValueError as exc:
        raise ModelError(f"model file {path}: {exc}") from None


def read_face(index: int, image: np.ndarray, to_model: np.ndarray) -> Face:
    """Face ``index`` of a native file from its arrays; ValueError naming it when they are malformed."""
    if image.dtype != np.uint8 or to_model.dtype.kind != "f":
        raise ValueError(f"face {index} must be a uint8 image and a float mapping, got {image.dtype} and "
                         f"{to_model.dtype}")
    try:
        return Face(image, to_model)
    except ValueError as exc:
        raise ValueError(f"face {index}: {exc}") from None


def read_model(path: str | Path) -> Model:
    """Read one model file of either format, chosen by its suffix."""
    name = str(path)
    if name.endswith(NATIVE_SUFFIX):
        return read_native_model(path)
    if name.endswith(".xml"):
        return read_xml_model(path)
    raise ModelError(f"model file {path}: unknown format (expected {NATIVE_SUFFIX} or {XML_SUFFIX})")


@dataclass
class ModelDatabase:
    """The models a detector knows, with their descriptors stacked for matching.

    ``descriptors`` (F, 128) float32 unit rows over all models, ``model_of_row`` (F,) the model index of
    each row and ``offsets`` (M + 1,) where each model's rows start.
    """
    models: list[Model]
    descriptors: np.ndarray = field(init=False, repr=False)
    model_of_row: np.ndarray = field(init=False, repr=False)
    offsets: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        names = [m.name for m in self.models]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ModelError(f"model database: duplicate model names {', '.join(dup)}")
        counts = np.array([len(m.points) for m in self.models], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.model_of_row = np.repeat(np.arange(len(self.models), dtype=np.int32), counts)
        self.descriptors = normalized_descriptors(
            np.concatenate([m.descriptors for m in self.models]) if self.models else np.zeros((0, 128), np.uint8))
        self.points = (np.concatenate([m.points for m in self.models]) if self.models
                       else np.zeros((0, 3), np.float32))
        self.normals = (np.concatenate([m.normals for m in self.models]) if self.models
                        else np.zeros((0, 3), np.float32))

    @property
    def names(self) -> list[str]:
        return [m.name for m in self.models]

    def index(self, name: str) -> int:
        return self.names.index(name)


def model_files(directory: str | Path) -> list[Path]:
    """Model files (native and XML) in a folder, sorted by file name."""
    directory = Path(directory)
    return sorted(p for p in directory.iterdir() if p.name.endswith(NATIVE_SUFFIX) or p.name.endswith(XML_SUFFIX))


def load_database(source: str | Path | list) -> tuple[ModelDatabase, list[str]]:
    """Load every model in a folder (or a list of files); returns the database and one error line per bad file.

    Models are ordered by name so that a database's content, not its file listing, fixes its order.
    """
    if isinstance(source, (str, Path)):
        source = Path(source)
        if not source.is_dir():
            raise ModelError(f"model database {source}: not a folder")
        files = model_files(source)
    else:
        files = [Path(p) for p in source]
    models, errors = {}, []
    for path in files:
        try:
            model = read_model(path)
        except ModelError as exc:
            errors.append(str(exc))
            continue
        if model.name in models:
            errors.append(f"model file {path}: model '{model.name}' already loaded from another file, skipped")
            continue
        models[model.name] = model
    return ModelDatabase([models[n] for n in sorted(models)]), errors


def database_hash(db: ModelDatabase) -> str:
    """The content hash (32 hex digits of SHA-256) of a database: its models' names, points, descriptors,
    boxes and (where a model has them) normals and faces, in order. Every message of a graph names it, so that
    indices into one database are never read against another."""
    h = hashlib.sha256(f"moped-db-v{FORMAT_VERSION}".encode())
    for m in db.models:
        for part in (m.name.encode(), m.points.astype("<f4").tobytes(), m.descriptors.tobytes(),
                     m.bbox.astype("<f4").tobytes(),
                     *([m.normals.astype("<f4").tobytes()] if m.has_normals else []),
                     *[b for f in m.faces for b in (f.image.tobytes(), str(f.image.shape).encode(),
                                                     f.to_model.astype("<f8").tobytes())]):
            h.update(len(part).to_bytes(8, "little"))
            h.update(part)
    return h.hexdigest()[:32]


def cache_dir() -> Path:
    """The user's cache folder for moped-flow (``$XDG_CACHE_HOME/moped-flow``, else ``~/.cache/moped-flow``)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "moped-flow"


def snapshot_database(db: ModelDatabase, digest: str, root: Path | None = None) -> Path:
    """The database as native files in ``root/databases/HASH`` (written once, atomically; the cache by
    default), so that every process of a run loads exactly what the launcher loaded, whatever happens to
    the user's models folder while the graph runs. ``digest`` is ``database_hash(db)``, which the caller has
    computed already (it names the run's database)."""
    folder = (root or cache_dir()) / "databases" / digest
    if folder.is_dir():
        return folder
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=folder.parent))
        for model in db.models:
            write_native_model(model, staging)
    except OSError as exc:
        raise ModelError(f"model database snapshot {folder}: {exc.strerror or exc}") from None
    try:
        staging.rename(folder)
    except OSError:  # another launcher wrote the same snapshot first
        shutil.rmtree(staging, ignore_errors=True)
    return folder
