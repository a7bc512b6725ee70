"""Step 7, before filtering: a plane's two poses told apart by its appearance.

A small or distant plane shows little perspective, so its keypoints often fit both of the two poses a
plane's image allows (IPPE's two solutions, T. Collins, A. Bartoli, IJCV 2014) about equally well
(``pose.plane_ambiguity``); the fine pass then hands on both (``Hypothesis.mirror``). Where the model keeps
the printed face of that plane (``Model.faces``), every pixel of the face can vote, not only its keypoints:
the face is warped into the frame under each pose and each pose is refined on the pixels (direct
alignment: S. Baker, I. Matthews, "Lucas-Kanade 20 years on", IJCV 2004; here Levenberg-Marquardt over the
six pose parameters, with the face's gain and offset solved in closed form at every step). The differences
in squared residual between the two fits, summed over cells of the face about 8 x 8 image pixels, are
regressed on how much the two fits disagree in each cell; the squared t statistic of that slope is the
statistic the keypoints' evidence is (twice a log-likelihood ratio). The two add, and the better pose is
kept when their sum reaches the keypoints' bound (``min_evidence``); a plane nearly face-on, whose two
aligned poses stay near each other, gets their midpoint; neither is reported otherwise, or when the model
has no face (``resolve_plane_poses``). Cells that look like the face under neither pose (an occluder) take
no part, nor do cells printed blank, which look like nothing. The print is compared through the blur
that explains the image best (``FaceAlignment.match_blur``), and only where the camera blurred in nothing
from beyond the face's outline (``FaceAlignment.within_print``).
"""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from common.detect.camera import Camera, pinhole_crop
from common.detect.geometry import matrix_to_rvec, midpoint_pose, rvec_angle_deg, rvec_to_matrix, turn_per_rvec
from common.detect.config import RansacConfig
from common.detect.matching import Matches
from common.detect.pose import Hypothesis, keypoint_evidence
from common.models.database import Face, ModelDatabase

TEMPLATE_MAX_SIDE = 128  # px: the face is compared at about its projected size, and never larger than this
CELL = 8                 # image px: about the side of the cells, the test's samples and what an occluder covers
FLAT_STD = 2.0           # grey levels: a face cell with less contrast than a camera's noise shows no pattern
BLURS = (0.0, 0.5, 1.0, 1.5, 2.0)  # image px: Gaussian sigmas the face's print may be seen through
CONVERGED = 1e-6         # the pixels' alignment stops when a step lowers its cost by less than this of it


def face_homography(K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, face: Face) -> np.ndarray:
    """The homography (3, 3) taking face pixels (u, v, 1) to image pixels under the pose (rvec, tvec)."""
    M = rvec_to_matrix(np.asarray(rvec, np.float64)) @ face.to_model
    M[:, 2] += np.asarray(tvec, np.float64)
    return K @ M


def face_corners(face: Face, H: np.ndarray) -> np.ndarray:
    """The face image's four outer corners (4, 2) in the image under ``H``."""
    h, w = face.image.shape
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    return cv2.perspectiveTransform(corners.reshape(-1, 1, 2), H).reshape(-1, 2)


def face_template(face: Face, projected_area: float) -> tuple[np.ndarray, np.ndarray]:
    """The face image halved (``cv2.pyrDown``) until it has at most twice its projected size a side (one
    to four template pixels to an image pixel) and ``TEMPLATE_MAX_SIDE`` px: (template float32, S), S (3, 3)
    taking template pixels to face pixels."""
    template, level = face.image.astype(np.float32), 0
    while min(template.shape) >= 16 and (template.size / 4 >= projected_area
                                         or max(template.shape) > TEMPLATE_MAX_SIDE):
        template, level = cv2.pyrDown(template), level + 1
    return template, np.diag([2.0 ** level, 2.0 ** level, 1.0])  # pyrDown centres pixel i on pixel 2i


class FaceAlignment:
    """A face compared with the frame under a pose: the template, the pinhole view of the frame around the
    face (``camera.pinhole_crop``) with its gradients, and the template pixels compared (``pixels``, at
    first those every given pose shows inside the frame) with their model points."""

    def __init__(self, gray: np.ndarray, face: Face, camera: Camera, poses: list[np.ndarray], margin: int = 8):
        self.face, self.K = face, camera.K
        homographies = [face_homography(self.K, p[:3], p[3:], face) for p in poses]
        corners = np.concatenate([face_corners(face, H) for H in homographies])
        area = float(np.mean([abs(cv2.contourArea(face_corners(face, H).astype(np.float32))) for H in homographies]))
        self.template, S = face_template(face, max(area, 1.0))
        # the cells' side in template pixels: CELL image pixels (the template has 1-2 pixels a side to one)
        self.per_px = np.sqrt(self.template.size / max(area, 1.0))
        self.cell_side = int(np.clip(round(CELL * self.per_px), CELL, 2 * CELL))
        x0, y0 = np.maximum(np.floor(corners.min(0)).astype(int) - margin, 0)
        x1, y1 = np.minimum(np.ceil(corners.max(0)).astype(int) + margin, [gray.shape[1], gray.shape[0]])
        self.origin = np.array([x0, y0], np.float64)
        self.crop, held = np.zeros((1, 1), np.float32), np.zeros((1, 1), np.uint8)
        if x1 > x0 and y1 > y0:
            crop, held = pinhole_crop(camera, gray, int(x0), int(y0), int(x1), int(y1))
            self.crop = crop.astype(np.float32)
        # the crop and its x and y gradients as one 3-channel image: one remap samples all three
        self.sampled = cv2.merge([self.crop] + [cv2.Sobel(self.crop, cv2.CV_32F, dx, 1 - dx, ksize=3) / 8
                                                for dx in (1, 0)])
        shift = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
        inside = np.ones(self.template.shape, bool)
        for H in homographies:  # template pixels that H takes at least 2 px inside the crop's image pixels
            seen = cv2.warpPerspective(held, shift @ H @ S, self.template.shape[::-1],
                                       flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
            inside &= cv2.erode(seen, np.ones((3, 3), np.uint8), iterations=2) > 0
        self.to_model = face.to_model @ S
        self.keep(inside)
        self.match_blur(poses)
        self.keep(self.pixels & self.within_print())

    def within_print(self) -> np.ndarray:
        """The template pixels (a mask) more than half a pixel and two blur sigmas (``blur``, image px)
        inside the face's outline: nearer it, the camera blurred in whatever lies beyond the face, which the
        template does not hold, and a pose a fraction of a pixel off moves the outline across those pixels."""
        rim = int(np.ceil((0.5 + 2.0 * self.blur) * self.per_px))
        h, w = self.template.shape
        out = np.zeros((h, w), bool)
        out[rim:h - rim, rim:w - rim] = True
        return out

    def match_blur(self, poses: list[np.ndarray]) -> None:
        """Blur the template as the camera blurred the face: by whichever of ``BLURS`` lets it explain the
        crop best (least residual) under the best of ``poses``. Lens, focus, motion and resampling blur an
        image; a sharp print compared with it leaves residuals along every edge of its pattern, and a pose
        a few degrees off that smears the print where it is sharpest can then fit the image better than the
        true one (a 86 px card 20 degrees off was preferred so by twice the log-likelihood ratio 155)."""
        sharp, self.blur = self.template, 0.0
        if not self.pixels.any():
            return
        templates = [cv2.GaussianBlur(sharp, (0, 0), s * self.per_px) if s > 0 else sharp for s in BLURS]
        costs = []
        for template in templates:
            self.template = template
            self.sample_template()
            costs.append(min(self.linearize(rvec_to_matrix(p[:3]), p[3:])[0] for p in poses))
        best = int(np.argmin(costs))
        self.blur, self.template = BLURS[best], templates[best]
        self.sample_template()

    def keep(self, pixels: np.ndarray) -> None:
        """Compare the template pixels ``pixels`` (a mask of the template) from now on."""
        self.pixels = pixels
        v, u = np.nonzero(pixels)
        self.points = (self.to_model @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)).T
        cells_x = -(-self.template.shape[1] // self.cell_side)
        self.cell = (v // self.cell_side) * cells_x + u // self.cell_side
        self.cells = int(self.cell.max()) + 1 if len(self.cell) else 0
        self.n = np.bincount(self.cell, None, self.cells)
        self.sample_template()

    def sample_template(self) -> None:
        """The template's values at the compared pixels, the cells they show a pattern in, and the gain
        and offset basis: what ``keep`` derives from the template itself (``match_blur`` changes it)."""
        self.t = self.template[self.pixels].astype(np.float64)
        mean = np.bincount(self.cell, self.t, self.cells) / np.maximum(self.n, 1)
        spread = np.bincount(self.cell, self.t * self.t, self.cells) / np.maximum(self.n, 1) - mean * mean
        self.textured = (self.n > 0) & (spread >= FLAT_STD ** 2)  # the cells whose print shows a pattern
        self.basis = np.stack([(self.t - self.t.mean()) / (self.t.std() + 1e-9), np.ones_like(self.t)], 1)
        self.basis_pinv = np.linalg.pinv(self.basis)

    def fit_out(self, y: np.ndarray) -> np.ndarray:
        """``y`` (N,) or (N, k) less its least-squares fit by the template's gain and offset."""
        return y - self.basis @ (self.basis_pinv @ y)

    def unoccluded(self, pose: np.ndarray, min_correlation: float = 0.5) -> np.ndarray:
        """The compared pixels (a template mask) that the face explains under ``pose``: those of the cells
        whose pixels correlate with the face's by at least ``min_correlation`` (a covered cell, flat or
        another texture, hardly correlates), less the pixels more than three robust sigmas off the face's
        gain (the median of those cells' own) and offset (the median remainder)."""
        R, t = rvec_to_matrix(np.asarray(pose[:3], np.float64)), np.asarray(pose[3:], np.float64)
        X = self.points @ R.T + t
        seen = self._sample(self._crop_xy(X, 1.0 / X[:, 2]))[:, 0]

        def cells(w):
            return np.bincount(self.cell, w, self.cells)

        n = np.maximum(self.n, 1)
        tc, sc = self.t - (cells(self.t) / n)[self.cell], seen - (cells(seen) / n)[self.cell]
        tt, ss, ts = cells(tc * tc), cells(sc * sc), cells(tc * sc)
        face = ts / np.sqrt(tt * ss + 1e-12) >= min_correlation
        if not face.any():
            return np.zeros_like(self.pixels)
        gain = float(np.median(ts[face] / tt[face]))
        rest = seen - gain * self.t
        r = rest - np.median(rest[face[self.cell]])
        sigma = 1.4826 * float(np.median(np.abs(r[face[self.cell]])))
        out = self.pixels.copy()
        out[self.pixels] = face[self.cell] & (np.abs(r) <= 3.0 * max(sigma, 1e-6))
        return out

    def _crop_xy(self, X: np.ndarray, iz: np.ndarray) -> np.ndarray:
        """Crop coordinates (N, 2) of camera-frame points ``X`` (N, 3), ``iz`` their inverse depths."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        return np.stack([fx * X[:, 0] * iz + cx, fy * X[:, 1] * iz + cy], 1) - self.origin

    def _sample(self, xy: np.ndarray) -> np.ndarray:
        """The crop and its x and y gradients bilinearly at crop points ``xy`` (N, 2): (N, 3) float64."""
        m = xy.astype(np.float32).reshape(-1, 1, 2)
        out = cv2.remap(self.sampled, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(len(xy), 3).astype(np.float64)

    def linearize(self, R: np.ndarray, t: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Under the pose (R, t): the residuals (the crop's intensities at the pixels' projections less the
        template's best gain and offset fit to them), their sum of squares, and their Jacobian (N, 6) with
        respect to a rotation turn applied on the left and a translation step (the fit projected out)."""
        Y = self.points @ R.T
        X = Y + t
        iz = 1.0 / X[:, 2]
        seen, gx, gy = self._sample(self._crop_xy(X, iz)).T
        # J = [Y x g, g] with g = dI/dX, the image gradient through the projection: a turn w moves X by
        # w x Y, so dI/dw = g . (w x Y) = w . (Y x g); a translation step moves X by itself
        J = np.empty((len(iz), 6))
        g = J[:, 3:]
        g[:, 0] = gx * (self.K[0, 0] * iz)
        g[:, 1] = gy * (self.K[1, 1] * iz)
        g[:, 2] = -(g[:, 0] * X[:, 0] + g[:, 1] * X[:, 1]) * iz
        J[:, 0] = Y[:, 1] * g[:, 2] - Y[:, 2] * g[:, 1]
        J[:, 1] = Y[:, 2] * g[:, 0] - Y[:, 0] * g[:, 2]
        J[:, 2] = Y[:, 0] * g[:, 1] - Y[:, 1] * g[:, 0]
        r, J = self.fit_out(seen), self.fit_out(J)
        return float(r @ r), r, J

    def information(self, pose: np.ndarray) -> np.ndarray:
        """What the compared pixels know of ``pose`` (6,: rvec, tvec; refined on them): the inverse of its
        covariance (6, 6, in rvec and tvec steps), with the cells as the independent samples (as
        ``cell_slope_evidence`` takes them): the sandwich A^-1 B A^-1, A = J^T J over the pixels, B the sum
        over the cells of (J_c^T r_c)(J_c^T r_c)^T, which holds however the pixels of a cell correlate
        (cluster-robust covariance: H. White, Econometrica 48, 1980), times m / (m - 6) for m cells."""
        _, r, J = self.linearize(rvec_to_matrix(np.asarray(pose[:3], np.float64)), np.asarray(pose[3:], np.float64))
        J[:, :3] = J[:, :3] @ turn_per_rvec(pose[:3])
        G = np.stack([np.bincount(self.cell, J[:, k] * r, self.cells) for k in range(6)], 1)[self.n > 0]
        A = J.T @ J
        return A @ np.linalg.pinv(G.T @ G * len(G) / max(len(G) - 6, 1)) @ A

    def refine(self, pose: np.ndarray, iterations: int = 60) -> tuple[float, np.ndarray, np.ndarray]:
        """``pose`` (6,: rvec, tvec) refined on the pixels by Levenberg-Marquardt: (sum of squared
        residuals, pose, residuals). It stops when a step lowers the cost by under ``CONVERGED`` of it: a
        nearly face-on plane's pixels fix its tilt only along a shallow valley, where a looser stop leaves
        two starts degrees apart on the way to one minimum."""
        R, t = rvec_to_matrix(np.asarray(pose[:3], np.float64)), np.asarray(pose[3:], np.float64).copy()
        cost, r, J = self.linearize(R, t)
        damping = 1e-3
        for _ in range(iterations):
            A = J.T @ J
            step = np.linalg.solve(A + damping * np.diag(np.diag(A) + 1e-12), -J.T @ r)
            R2, t2 = rvec_to_matrix(step[:3]) @ R, t + step[3:]
            trial = self.linearize(R2, t2)
            if trial[0] < cost:
                done = cost - trial[0] < CONVERGED * cost
                R, t, (cost, r, J), damping = R2, t2, trial, damping * 0.3
                if done:
                    break
            else:
                damping *= 10.0
                if damping > 1e6:
                    break
        return cost, np.concatenate([matrix_to_rvec(R), t]), r


def appearance_evidence(gray: np.ndarray, face: Face, camera: Camera, pose: np.ndarray, other: np.ndarray,
                        min_cells: int = 8) -> tuple[float, np.ndarray, np.ndarray] | None:
    """How much better ``pose`` than ``other`` (each (6,): rvec, tvec) explains the face's pixels, each
    refined on them first: the squared t statistic (signed: positive when ``pose`` fits better) of how the
    cells' differences in squared residual follow the two fits' disagreement there
    (``cell_slope_evidence``), which is twice the log-likelihood ratio for a Gaussian slope. None (the
    face is not seen) with fewer than ``min_cells`` cells compared, or when under half of the cells in view
    whose print has a pattern (``FLAT_STD``) look like the face: then it is not this face (a look-alike,
    another card), or too little of it. A blank cell looks like nothing under any pose, so it is no sign
    of either.

    The cells are the independent samples, so the test needs no noise model (blur, JPEG and resampling
    correlate neighbouring pixels' errors, and the face's print never matches the image exactly); a cell is
    about ``CELL`` image pixels a side, whatever the template's resolution, so that each holds as many
    independent samples. Cells that look like the face under neither pose (``FaceAlignment.unoccluded``:
    an occluder) are left out first (a cell only one pose explains is the evidence sought); after the first
    fits, so are pixels both fits leave more than three robust sigmas off (a highlight; a pixel only one
    fit leaves so far is evidence too, and the better first fit's outliers alone tilted the second fits its
    way), and both poses are refined again without them. Returns (evidence, ``pose`` refined, ``other`` refined, the
    alignment)."""
    alignment = FaceAlignment(gray, face, camera, [pose, other])
    seen = int(np.count_nonzero(alignment.textured))
    alignment.keep(alignment.unoccluded(pose) | alignment.unoccluded(other))
    if 2 * int(np.count_nonzero(alignment.textured)) < seen:
        return None
    starts = [pose, other]
    for robust in (False, True):
        if int(np.count_nonzero(alignment.n)) < min_cells:
            return None
        fits = [alignment.refine(p) for p in starts]
        starts = [f[1] for f in fits]
        if not robust:
            off = np.ones(int(np.count_nonzero(alignment.pixels)), bool)
            for f in fits:
                sigma = 1.4826 * float(np.median(np.abs(f[2] - np.median(f[2]))))
                off &= np.abs(f[2]) > 3.0 * max(sigma, 1e-6)
            outliers = np.zeros(alignment.pixels.shape, bool)
            outliers[alignment.pixels] = off
            alignment.keep(alignment.pixels & ~outliers)
    evidence = cell_slope_evidence(alignment, fits[0][2], fits[1][2], min_cells)
    return None if evidence is None else (evidence, fits[0][1], fits[1][1], alignment)


def cell_slope_evidence(alignment: FaceAlignment, r_pose: np.ndarray, r_other: np.ndarray,
                        min_cells: int) -> float | None:
    """The squared t statistic (signed) of the slope b in d_c = b s_c + e_c over the cells c: d_c sums the
    difference in squared residual r_other^2 - r_pose^2, s_c the squared difference (r_other - r_pose)^2
    of the two fits' residuals. If ``pose`` is right, r_other = r_pose + (what ``other`` mispredicts), so
    d_c = s_c + noise (b = 1); if ``other`` is, b = -1. Regressing on s_c weighs each cell by how much the
    two poses disagree there: a small plane's two poses differ only near its far corners, and the mean of
    d_c (a plain t test of the cells) spends most of its samples on cells where they agree, and counts
    the spread of the signal itself as noise. None with fewer than ``min_cells`` cells."""
    cells = alignment.n > 0
    d = np.bincount(alignment.cell, r_other ** 2 - r_pose ** 2, alignment.cells)[cells]
    s = np.bincount(alignment.cell, (r_other - r_pose) ** 2, alignment.cells)[cells]
    if len(d) < min_cells:
        return None
    ss = float(s @ s) + 1e-12
    slope = float(s @ d) / ss
    sigma = np.sqrt(float(np.sum((d - slope * s) ** 2)) / (len(d) - 1))
    t = slope * np.sqrt(ss) / (sigma + 1e-12)
    return float(np.sign(t) * t * t)


def plane_face(db: ModelDatabase, h: Hypothesis, points: np.ndarray) -> Face | None:
    """The face of model ``h.model`` on whose plane every point of the consensus ``points`` (N, 3) lies
    (within 1% of the model's size), if it has one."""
    model = db.models[h.model]
    tolerance = 0.01 * float(np.linalg.norm(model.bbox[1] - model.bbox[0]))
    return next((f for f in model.faces if f.contains(points, tolerance)), None)


def resolve_plane_poses(hypotheses: list[Hypothesis], db: ModelDatabase, matches: Matches,
                        gray: np.ndarray | None, camera: Camera,
                        config: RansacConfig) -> tuple[list[Hypothesis], list[np.ndarray | None]]:
    """The hypotheses, each two-fold ambiguous one (``mirror`` set) replaced by a pose its face's pixels
    give (``decide_plane_pose``); where nothing decides (no face, no image, too little of the face seen,
    or two poses too far apart for either to stand for both), by the keypoints' pose when its mirror lies
    within ``config.max_ambiguity_deg`` of it, and by neither otherwise. ``gray`` is the frame as it comes
    from ``camera``. Returns the hypotheses and, for each pose the face gave, what its pixels know of it
    (``FaceAlignment.information``; None for the others)."""
    out, faces = [], []
    for h in hypotheses:
        decided = decide_plane_pose(h, db, matches, gray, camera, config) if len(h.mirror) else None
        if decided is not None:
            out.append(decided[0])
            faces.append(decided[1])
        elif len(h.mirror) == 0 or rvec_angle_deg(h.rvec, h.mirror[:3]) <= config.max_ambiguity_deg:
            out.append(h if len(h.mirror) == 0 else replace(h, mirror=np.zeros(0)))
            faces.append(None)
    return out, faces


def decide_plane_pose(h: Hypothesis, db: ModelDatabase, matches: Matches, gray: np.ndarray | None,
                      camera: Camera, config: RansacConfig) -> tuple[Hypothesis, np.ndarray] | None:
    """The pose of ``h``'s plane its face's pixels give, and what they know of it
    (``FaceAlignment.information``): both poses are aligned on the face
    (``appearance_evidence``), and the one the evidence of its keypoints (``pose.keypoint_evidence``) and
    of its pixels together support by at least ``config.min_evidence`` is kept (two log-likelihood ratios
    of nearly independent measurements, so they add). When neither is, but the two aligned poses lie
    within twice ``config.max_ambiguity_deg`` of each other, their midpoint (``midpoint_pose``), which is
    within ``max_ambiguity_deg`` of whichever is right: a plane nearly face-on has its two poses either side
    of the truth, and its pixels fix its tilt only along a shallow valley between them. None otherwise, or
    when the model has no face on that plane or too little of it is seen."""
    face = plane_face(db, h, matches.xyz[h.support]) if gray is not None else None
    if face is None:
        return None
    pose = np.concatenate([h.rvec, h.tvec]).astype(np.float64)
    compared = appearance_evidence(gray, face, camera, pose, h.mirror)
    if compared is None:  # not this face, or too little of it
        return None
    evidence, on_face, mirror_on_face, alignment = compared
    evidence += keypoint_evidence(matches.xyz[h.support].astype(np.float64),
                                  matches.xy[h.support].astype(np.float64), camera.K, pose, h.mirror, config)
    if abs(evidence) >= config.min_evidence:
        kept = on_face if evidence > 0 else mirror_on_face
    elif rvec_angle_deg(on_face[:3], mirror_on_face[:3]) <= 2 * config.max_ambiguity_deg:
        kept = midpoint_pose(on_face, mirror_on_face)
    else:
        return None
    return Hypothesis(h.model, kept[:3].copy(), kept[3:].copy(), h.support, h.score), alignment.information(kept)
