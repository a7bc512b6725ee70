"""The real MOPED example frames and what a person sees in them (issue 2's table).

``CLEARLY_VISIBLE`` must all be found; ``AT_MOST`` bounds how often a model may be reported (clearly visible
plus partly hidden instances: the kettle behind boxes, a can on top of a stack, a box held in a hand).
"""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT.parent / "shared" / "moped-example"
MODELS = EXAMPLE / "models"
IMAGES = EXAMPLE / "images"
CAMERA = EXAMPLE / "camera.yaml"
ORIGINAL = EXAMPLE / "original-detections.tsv"

needs_real_data = pytest.mark.skipif(
    not MODELS.is_dir(), reason=f"real MOPED data not found at {EXAMPLE} (clone beside ../shared to run)")

ABSENT = {"dasani", "notebook", "poptarts"}

_BASE = {"ricepilaf": 2, "tomatosoup": 2, "juicebox_front": 2, "coke_can": 1, "teakettle": 1,
         "juicebox": 1, "rice_tuscan": 1}
_LATER = {"ricepilaf": 1, "tomatosoup": 1, "juicebox_front": 2, "coke_can": 1, "juicebox": 1, "rice_tuscan": 2}

CLEARLY_VISIBLE = {
    "image_0001.jpg": _BASE,
    "image_0002.jpg": _BASE,
    "image_0003.jpg": {**_LATER, "teakettle": 1},
    "image_0004.jpg": {**_LATER, "ricepilaf": 2},
    "image_0005.jpg": _LATER,
    "image_0006.jpg": {**_LATER, "juice_bottle": 1},
}

# Partly hidden instances that may also be reported: the left rice pilaf box behind the hand (0003,
# 0005, 0006), the soup can on top of the stack, the kettle behind the boxes, and the rice_tuscan box
# held in the hand (0004) and then set down behind (0005, 0006).
AT_MOST = {
    "image_0001.jpg": _BASE,
    "image_0002.jpg": _BASE,
    "image_0003.jpg": {**CLEARLY_VISIBLE["image_0003.jpg"], "ricepilaf": 2, "tomatosoup": 2},
    "image_0004.jpg": {**CLEARLY_VISIBLE["image_0004.jpg"], "tomatosoup": 2, "teakettle": 1, "rice_tuscan": 3},
    "image_0005.jpg": {**CLEARLY_VISIBLE["image_0005.jpg"], "ricepilaf": 2, "tomatosoup": 2, "teakettle": 1,
                       "rice_tuscan": 3},
    "image_0006.jpg": {**CLEARLY_VISIBLE["image_0006.jpg"], "ricepilaf": 2, "tomatosoup": 2, "teakettle": 1,
                       "rice_tuscan": 3},
}

# The original system's published example (data README), on image_0002.
PUBLISHED_0002 = [
    ("rice_tuscan", (-0.255514, -0.0222469, 0.684658), (0.408402, 0.260994, 0.680898, 0.549062)),
    ("tomatosoup", (-0.00130296, -0.0444741, 0.66978), (0.817685, 0.228818, -0.125879, 0.513018)),
    ("juicebox_front", (0.157076, 0.10395, 0.615698), (0.41425, 0.661457, -0.520787, 0.345907)),
]


def read_original_detections() -> dict[str, list[tuple[str, tuple, tuple, float]]]:
    """``original-detections.tsv`` as {image: [(model, t, q, score)]}."""
    out: dict[str, list] = {}
    lines = ORIGINAL.read_text().splitlines()[1:]
    for line in lines:
        image, model, *vals = line.split("\t")
        v = [float(x) for x in vals]
        out.setdefault(image, []).append((model, tuple(v[0:3]), tuple(v[3:7]), v[7]))
    return out
