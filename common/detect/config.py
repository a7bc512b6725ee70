"""Pipeline configuration: one dataclass per step, with the original MOPED's defaults.

Every value can be overridden from a mapping (``dataflow.yaml``'s ``config:`` section) or from the
command line (``--set section.key=value``). Unknown sections or keys are rejected by name.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

MATCHER_MODES = ("moped", "simple", "posesec", "brute", "exact", "opencl")
SEARCH_INDEXES = ("hnsw", "hnsw-pq", "ivf-hnsw", "kdtree")


class ConfigError(ValueError):
    """A configuration key or value that does not exist or does not parse."""


# OpenCV's RNG seed before each randomised index build (FLANN's kd-trees, the benchmarks' LSH tables): any
# constant, so that an index depends on its database alone.
INDEX_SEED = 20100503

MAX_MESSAGE_BYTES = 256 << 20  # zenoh carries more; nothing in the graph needs it (a 4000x3000 PNG is ~30 MB)


@dataclass(frozen=True)
class ExtractionConfig:
    """OpenCV SIFT parameters (OpenCV's defaults; ``nfeatures = 0`` keeps every keypoint).

    ``precise_upscale``: OpenCV's doubled first octave places every keypoint a quarter pixel right of and
    below where it is (measured: +0.25 px in x and y at any scale); its precise upscaling does not. Off by
    default: the real models come from the original's SIFT, and with it on, the rice_tuscan box of the real
    frames settled in its second minimum (19 mm off) on 9 of 20 RANSAC seeds instead of 0 (README).

    ``max_pixels``: a larger image is refused before it is decoded (a small file can declare a huge image,
    and SIFT on it takes gigabytes); the default leaves room for 4000x3000 frames and more.
    """
    max_pixels: int = 40_000_000
    nfeatures: int = 0
    n_octave_layers: int = 3
    contrast_threshold: float = 0.04
    edge_threshold: float = 10.0
    sigma: float = 1.6
    precise_upscale: bool = False


@dataclass(frozen=True)
class MatchingConfig:
    """Feature matching (paper section V-B).

    ``mode``: ``moped`` (one index over all models, k-ANN, per-model ratio test), ``simple`` (one index,
    2-NN), ``posesec`` (one kd-tree per model, 2-NN each), ``brute`` (exact 2-NN per model, ratio test per
    model), ``exact`` (the ``moped`` rule on the exact k-NN of the whole database, numpy) or ``opencl``
    (``exact`` on an OpenCL device: ``opencl_device`` is an index or a name substring, empty for the first
    GPU, else the first device).
    ``index``: the approximate search behind ``moped`` and ``simple``: ``hnsw`` (a navigable small-world
    graph, faiss; ``hnsw_m`` links per node, ``hnsw_ef_build`` / ``hnsw_ef`` candidates kept while building
    / searching), ``hnsw-pq`` (the same graph over product-quantised codes of ``pq_bytes`` bytes, its
    ``rerank`` best candidates re-ranked by exact distance), ``ivf-hnsw`` (an inverted file of ``ivf_nlist``
    lists, 0: about 4 sqrt(rows), whose centroids an HNSW graph searches; ``ivf_nprobe`` lists scanned,
    descriptors as bytes) or ``kdtree`` (the paper's randomised kd-trees, FLANN; ``trees``, ``checks``, which
    ``posesec`` uses too). README, "Matching at 1,000 models", measures them.
    ``ratio`` bounds the *squared* distance ratio d1^2 / d2^2, as the original does; in ``moped`` mode
    the second neighbour is a different point: one of the same model within ``same_point_m`` (metres)
    of the nearest is the same point again.
    """
    mode: str = "moped"
    index: str = "hnsw"
    k: int = 4
    ratio: float = 0.8
    same_point_m: float = 0.001
    hnsw_m: int = 16
    hnsw_ef_build: int = 80
    hnsw_ef: int = 10
    pq_bytes: int = 32
    rerank: int = 16
    ivf_nlist: int = 0
    ivf_nprobe: int = 8
    trees: int = 4
    checks: int = 64
    threads: int = 2
    opencl_device: str = ""


@dataclass(frozen=True)
class ClusteringConfig:
    """Mean shift of each model's matches in image space (flat kernel, pixels)."""
    radius: float = 200.0
    merge_radius: float = 20.0
    min_points: int = 7
    max_iterations: int = 100


# A plane's pose is reported when it is at least 99 times likelier than its mirror: 2 ln 99. With the two
# equally likely beforehand, the reported one is then the right one with probability 0.99 or more.
MIRROR_EVIDENCE = 9.19


@dataclass(frozen=True)
class RansacConfig:
    """One RANSAC + Levenberg-Marquardt pass over clusters.

    ``max_error_sq`` is the squared reprojection error (px^2) under which a correspondence is consistent;
    a hypothesis needs at least ``min_inliers`` of them. ``max_objects`` hypotheses are sought per cluster.
    A planar consensus whose mirror pose (the other IPPE solution, refined: a second minimum) is less than
    ``min_evidence`` worse (twice the log-likelihood ratio, ``pose.plane_ambiguity``) is two-fold
    ambiguous: its hypothesis carries both poses, and step 7 keeps the one the plane's appearance and
    keypoints together support by ``min_evidence`` (``appearance``); where nothing decides, the keypoints'
    pose when the mirror is within ``max_ambiguity_deg`` of it, and neither otherwise (``min_evidence`` 0
    turns this off).
    """
    iterations: int = 100
    lm_iterations: int = 200
    max_objects: int = 4
    min_inliers: int = 7
    max_error_sq: float = 10.0
    confidence: float = 0.99
    min_evidence: float = 0.0
    max_ambiguity_deg: float = 10.0

    def __post_init__(self):
        # Bounds that no useful pass exceeds: values outside come from a typo or a forged Work message,
        # and 1e9 iterations or a confidence of 1 - 1e-12 would hold a worker for hours.
        for name, lo, hi in RANSAC_BOUNDS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
                raise ConfigError(f"ransac {name}={value!r} is outside [{lo:g}, {hi:g}]")


MAX_RANSAC_ITERATIONS = 10_000
RANSAC_BOUNDS = (("iterations", 1, MAX_RANSAC_ITERATIONS), ("lm_iterations", 0, 10_000), ("max_objects", 1, 100),
                 ("min_inliers", 4, 1_000_000), ("max_error_sq", 1e-6, 1e6), ("confidence", 0.01, 0.999999),
                 ("min_evidence", 0.0, 1e3), ("max_ambiguity_deg", 0.0, 180.0))


@dataclass(frozen=True)
class MergeConfig:
    """Assignment of matches to pose hypotheses by reprojection (cluster merging and pose filtering).

    A match supports a hypothesis when its squared reprojection error is under ``max_error_sq``; it adds
    1 / (err^2 + 1) to that hypothesis' score and goes to the supported hypothesis of highest score.
    Hypotheses left with fewer than ``min_points`` matches or a score under ``min_score`` are dropped, and
    (pose filtering) so is one with more than ``max_inside`` of its matches inside the silhouette of a
    stronger hypothesis of the same model (1.0 turns this off), or whose matches' convex hull covers less
    than ``min_coverage`` of its projected bounding box (a tiny patch standing for a large object).
    """
    max_error_sq: float = 4096.0
    min_points: int = 5
    min_score: float = 2.0
    max_inside: float = 1.0
    min_coverage: float = 0.0


@dataclass(frozen=True)
class VerificationConfig:
    """Verification of the final poses (``verification.verify_poses``).

    With ``guided``, each pose whose own inliers leave its position freer than ``guided_above`` of its
    distance (one standard deviation, as below) takes the image keypoints whose nearest model point (in
    descriptor space) projecting within the fine pass's error bound passes the ratio test (``ratio``, on
    squared distances) against the next different point there and is no farther in descriptor space than
    the pose's own matches; it is then refitted. A pose is dropped when one standard deviation of its position's first-order
    covariance, in the worst direction, exceeds ``max_position_sigma`` of its distance (a single camera
    measures depth relative to it; ``pose.pose_uncertainty``; 0 turns this off): the object is there, but
    its points do not say where. A pose aligned on its face is judged by its points and its face's pixels
    together.
    """
    guided: bool = True
    guided_above: float = 0.005
    ratio: float = 0.8
    max_position_sigma: float = 0.02


@dataclass(frozen=True)
class DetectorConfig:
    """All parameters of the seven steps, the RANSAC seed, and the threads the in-process pipeline
    spreads clusters over (the zenoh graph spreads them over worker processes instead)."""
    extraction: ExtractionConfig = field(default_factory=ExtractionConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    coarse: RansacConfig = field(default_factory=RansacConfig)
    merge: MergeConfig = field(default_factory=MergeConfig)
    fine: RansacConfig = field(default_factory=lambda: RansacConfig(
        iterations=100, lm_iterations=500, max_objects=1, min_inliers=8, max_error_sq=5.0,
        min_evidence=MIRROR_EVIDENCE))
    filter: MergeConfig = field(default_factory=lambda: MergeConfig(
        min_points=7, min_score=3.0, max_inside=0.5, min_coverage=0.02))
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    seed: int = 0
    threads: int = 2

    def with_overrides(self, overrides: Mapping[str, Any]) -> "DetectorConfig":
        """A copy with ``{section: {key: value}}`` or ``{"section.key": value}`` applied."""
        nested: dict[str, dict[str, Any]] = {}
        top: dict[str, Any] = {}
        for key, value in overrides.items():
            if isinstance(value, Mapping):
                nested.setdefault(key, {}).update(value)
            elif "." in key:
                section, _, name = key.partition(".")
                nested.setdefault(section, {})[name] = value
            else:
                top[key] = value
        changes: dict[str, Any] = {}
        for name, value in top.items():
            if name not in ("seed", "threads"):
                raise ConfigError(f"unknown configuration key '{name}'")
            changes[name] = _coerce(int, value, name)
        for section, values in nested.items():
            current = getattr(self, section, None)
            if not dataclasses.is_dataclass(current):
                raise ConfigError(f"unknown configuration section '{section}'")
            fields = {f.name: f for f in dataclasses.fields(current)}
            sub = {}
            for name, value in values.items():
                if name not in fields:
                    raise ConfigError(f"unknown configuration key '{section}.{name}'")
                sub[name] = _coerce(type(getattr(current, name)), value, f"{section}.{name}")
            changes[section] = dataclasses.replace(current, **sub)
        config = dataclasses.replace(self, **changes)
        if config.matching.mode not in MATCHER_MODES:
            raise ConfigError(f"unknown matcher mode '{config.matching.mode}' (choose from {', '.join(MATCHER_MODES)})")
        if config.matching.index not in SEARCH_INDEXES:
            raise ConfigError(f"unknown matching index '{config.matching.index}' (choose from {', '.join(SEARCH_INDEXES)})")
        return config


def _coerce(kind: type, value: Any, name: str) -> Any:
    try:
        if kind is bool and isinstance(value, str):
            return value.lower() in ("1", "true", "yes", "on")
        out = kind(value)
    except (TypeError, ValueError, OverflowError):  # OverflowError: int(inf)
        raise ConfigError(f"configuration key '{name}' expects {kind.__name__}, got {value!r}") from None
    if kind is float and not math.isfinite(out):
        raise ConfigError(f"configuration key '{name}' expects a finite number, got {value!r}")
    return out


def read_yaml(path, error: type[Exception], label: str, documents: bool = False):
    """A YAML file's document (safe loader, no aliases), or ``error`` with one line: ``label``, then the fault.
    With ``documents``, the list of its non-empty documents (what ``ros2 topic echo`` prints ends each
    message with ``---``).

    Aliases are refused, not bounded: nested ones grow exponentially with their count (72 aliases, eight
    levels of nine, stand for 9^9 strings: the launcher went past 3 GB printing them), and no camera or
    dataflow file needs them."""
    import yaml

    class NoAliases(yaml.SafeLoader):
        def compose_node(self, parent, index):
            if self.check_event(yaml.AliasEvent):
                event = self.peek_event()
                raise yaml.YAMLError(f"alias *{event.anchor} on line {event.start_mark.line + 1}: "
                                     f"aliases are not allowed")
            return super().compose_node(parent, index)

    try:
        loader = NoAliases(open(path).read())
    except OSError as exc:
        raise error(f"{label}: {exc.strerror or exc}") from None
    try:
        if documents:
            found = []
            while loader.check_data():
                doc = loader.get_data()
                if doc is not None:
                    found.append(doc)
            return found
        return loader.get_single_data()
    except yaml.YAMLError as exc:
        raise error(f"{label}: not valid YAML ({str(exc).splitlines()[0]})") from None
    finally:
        loader.dispose()


def parse_set_options(items: list[str]) -> dict[str, str]:
    """``["matching.k=30", ...]`` from ``--set`` into ``{"matching.k": "30"}``."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects section.key=value, got '{item}'")
        out[key.strip()] = value.strip()
    return out
