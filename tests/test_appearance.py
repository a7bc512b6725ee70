"""A plane's two poses told apart by its face (``common.detect.appearance``), on rendered cards with exact
ground truth: the truth against the mirror pose IPPE gives for the card's own projected points."""
import cv2
import numpy as np
import pytest

from bench.scenes import Card, Nuisance, card_face, render
from common.detect.appearance import FaceAlignment, appearance_evidence, resolve_plane_poses
from common.detect.camera import Camera, pinhole_crop
from common.detect.config import DetectorConfig, VerificationConfig
from common.detect.geometry import (midpoint_pose, project_points, rotation_angle_deg, rvec_to_matrix,
                                    turn_per_rvec)
from common.detect.matching import Matches
from common.detect.pose import Hypothesis, keypoint_evidence, plane_mirror, refine_pose
from common.models.builders import build_planar_model
from common.models.database import Model, ModelDatabase

CAMERA = Camera(1000.0, 1000.0, 640.0, 360.0, width=1280, height=720)
WIDTH = 0.1
FINE = DetectorConfig().fine
MIN_EVIDENCE = FINE.min_evidence


def card_pose(tilt_deg: float, px: float) -> tuple[np.ndarray, np.ndarray]:
    """A card ``px`` wide in the image, turned ``tilt_deg`` about an axis across the line of sight."""
    z = CAMERA.fx * WIDTH / px
    axis = np.array([np.cos(0.6), np.sin(0.6), 0.0])
    return np.radians(tilt_deg) * axis, np.array([0.03, -0.02, z])


def mirror_of(model: Model, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """The other IPPE solution for the card's points projected exactly under (rvec, tvec), refined."""
    uv, _ = project_points(CAMERA.K, rvec, tvec, model.points)
    xyz = model.points.astype(np.float64)
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(xyz, uv.astype(np.float64), CAMERA.K, None, flags=cv2.SOLVEPNP_IPPE)
    far = max(range(n), key=lambda i: rotation_angle_deg(rvec_to_matrix(rvec), rvec_to_matrix(rvecs[i].ravel())))
    r, t = refine_pose(xyz, uv.astype(np.float64), CAMERA.K, rvecs[far].ravel(), tvecs[far].ravel(), 200)
    return np.concatenate([r, t])


def card_matches(model: Model, rvec: np.ndarray, tvec: np.ndarray, noise_px: float = 0.3) -> Matches:
    """Every model point matched at its projection under (rvec, tvec), with Gaussian noise."""
    uv, _ = project_points(CAMERA.K, rvec, tvec, model.points)
    uv += np.random.default_rng(0).normal(0.0, noise_px, uv.shape)
    n = len(model.points)
    return Matches(np.arange(n), np.arange(n), np.zeros(n, np.int32), uv.astype(np.float32), model.points)


@pytest.fixture(scope="module")
def card():
    face = card_face(7)
    return face, build_planar_model(face, WIDTH, "card")


def scene(face, rvec, tvec, occluders=0, seed=3):
    return render([Card(7, WIDTH, rvec, tvec, "card", 1.1, 5.0, face)], CAMERA, seed,
                  Nuisance(light=0.15, blur=0.8, noise=2.5, jpeg=85, occluders=occluders)).image


def test_a_70px_cards_face_tells_its_pose_from_the_mirror_its_keypoints_cannot(card):
    face, model = card
    rvec, tvec = card_pose(35.0, 70.0)
    mirror = mirror_of(model, rvec, tvec)
    assert rotation_angle_deg(rvec_to_matrix(rvec), rvec_to_matrix(mirror[:3])) > 20  # a real alternative
    uv_true, _ = project_points(CAMERA.K, rvec, tvec, model.points)
    uv_mirror, _ = project_points(CAMERA.K, mirror[:3], mirror[3:], model.points)
    assert np.sqrt(np.mean(np.sum((uv_true - uv_mirror) ** 2, axis=1))) < 1.0  # under a pixel: SIFT's noise
    gray = cv2.cvtColor(scene(face, rvec, tvec), cv2.COLOR_BGR2GRAY)
    truth = np.concatenate([rvec, tvec])
    evidence = appearance_evidence(gray, model.faces[0], CAMERA, truth, mirror)[0]
    assert evidence >= MIN_EVIDENCE
    assert appearance_evidence(gray, model.faces[0], CAMERA, mirror, truth)[0] == pytest.approx(-evidence)


def test_resolve_plane_poses_keeps_the_pose_the_face_supports_aligned_on_it_and_drops_the_plane_without_face_or_image(card):
    face, model = card
    rvec, tvec = card_pose(40.0, 75.0)
    mirror = mirror_of(model, rvec, tvec)
    gray = cv2.cvtColor(scene(face, rvec, tvec, seed=5), cv2.COLOR_BGR2GRAY)
    support = np.arange(len(model.points))
    wrong_first = Hypothesis(0, mirror[:3], mirror[3:], support, 3.0, mirror=np.concatenate([rvec, tvec]))
    plain = Hypothesis(0, rvec, tvec, support, 2.0)
    db = ModelDatabase([model])
    matches = card_matches(model, rvec, tvec)
    resolved, faces = resolve_plane_poses([wrong_first, plain], db, matches, gray, CAMERA, FINE)
    assert [h.score for h in resolved] == [3.0, 2.0] and faces[0].shape == (6, 6) and faces[1] is None
    assert rotation_angle_deg(rvec_to_matrix(resolved[0].rvec), rvec_to_matrix(rvec)) < 1.0
    assert np.linalg.norm(resolved[0].tvec - tvec) < 0.01 * tvec[2]
    assert len(resolved[0].mirror) == 0 and resolved[1] is plain
    faceless = ModelDatabase([Model("card", model.points, model.descriptors, model.bbox, normals=model.normals)])
    assert resolve_plane_poses([wrong_first, plain], faceless, matches, gray, CAMERA, FINE) == ([plain], [None])
    assert resolve_plane_poses([wrong_first], db, matches, None, CAMERA, FINE) == ([], [])


@pytest.mark.parametrize("cover", ["flat", "textured"])
def test_a_card_a_third_covered_is_still_decided_for_its_true_pose(card, cover):
    """A flat or a textured occluder over the card's right third: its cells do not correlate with the face
    and do not vote; the rest decides."""
    face, model = card
    rvec, tvec = card_pose(45.0, 80.0)
    mirror = mirror_of(model, rvec, tvec)
    image = scene(face, rvec, tvec, seed=11)
    corners, _ = project_points(CAMERA.K, rvec, tvec, model.bbox_corners())
    x0, y0 = corners.min(0).astype(int)
    x1, y1 = corners.max(0).astype(int)
    block = image[y0 - 2:y1 + 3, x1 - (x1 - x0) // 3:x1 + 3]
    rng = np.random.default_rng(0)
    block[:] = (90 if cover == "flat" else
                cv2.GaussianBlur(rng.integers(0, 255, block.shape, dtype=np.uint8), (0, 0), 1.5))
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    assert appearance_evidence(gray, model.faces[0], CAMERA, np.concatenate([rvec, tvec]), mirror)[0] >= MIN_EVIDENCE


def test_a_card_mostly_blank_is_decided_by_its_printed_part(card):
    """A face whose left 60% is blank paper: its blank cells look like nothing, under any pose, and are
    neither evidence nor a sign that the face is not there; the printed part decides."""
    face = card[0].copy()
    face[:, : int(face.shape[1] * 0.6)] = 235
    model = build_planar_model(face, WIDTH, "blank")
    rvec, tvec = card_pose(35.0, 70.0)
    gray = cv2.cvtColor(scene(face, rvec, tvec), cv2.COLOR_BGR2GRAY)
    evidence = appearance_evidence(gray, model.faces[0], CAMERA, np.concatenate([rvec, tvec]),
                                   mirror_of(model, rvec, tvec))
    assert evidence is not None and evidence[0] >= MIN_EVIDENCE


def test_a_nearly_face_on_cards_undecided_poses_give_their_midpoint_nearer_the_truth_than_either(card):
    """80 px wide, tilted 3 degrees, its two poses 6 degrees either side (9 and -3): neither the face nor
    noisy keypoints reach the evidence needed, and the face's alignment brings the two near each other in
    the shallow valley its blurred print has along the tilt (0.4 degrees apart; 1-2 when the face was
    compared up to its outline); their midpoint is reported, within ``max_ambiguity_deg`` of whichever is
    right and nearer the truth than either pose given."""
    face, model = card
    rvec, tvec = card_pose(3.0, 80.0)
    gray = cv2.cvtColor(scene(face, rvec, tvec), cv2.COLOR_BGR2GRAY)
    pose, other = (np.concatenate(card_pose(tilt, 80.0)) for tilt in (9.0, -3.0))
    matches = card_matches(model, rvec, tvec, noise_px=1.5)
    support = np.arange(0, len(model.points), len(model.points) // 12)
    h = Hypothesis(0, pose[:3], pose[3:], support, 3.0, mirror=other)
    evidence, on_face, other_on_face, _ = appearance_evidence(gray, model.faces[0], CAMERA, pose, other)
    evidence += keypoint_evidence(matches.xyz[support].astype(np.float64), matches.xy[support].astype(np.float64),
                                  CAMERA.K, pose, other, FINE)
    assert abs(evidence) < MIN_EVIDENCE
    assert rotation_angle_deg(rvec_to_matrix(on_face[:3]), rvec_to_matrix(other_on_face[:3])) < 2 * FINE.max_ambiguity_deg
    resolved, faces = resolve_plane_poses([h], ModelDatabase([model]), matches, gray, CAMERA, FINE)
    middle = midpoint_pose(on_face, other_on_face)
    assert faces[0] is not None and np.allclose(np.r_[resolved[0].rvec, resolved[0].tvec], middle)
    for start in (on_face, other_on_face):
        assert rotation_angle_deg(rvec_to_matrix(middle[:3]), rvec_to_matrix(start[:3])) <= FINE.max_ambiguity_deg
    error = rotation_angle_deg(rvec_to_matrix(resolved[0].rvec), rvec_to_matrix(rvec))
    assert error < min(rotation_angle_deg(rvec_to_matrix(p[:3]), rvec_to_matrix(rvec)) for p in (pose, other))


def test_a_mirror_within_max_ambiguity_deg_that_nothing_decides_leaves_the_keypoints_pose(card):
    """Without a face to compare, a plane whose mirror lies 8 degrees from its pose is reported at its
    pose (both are within ``max_ambiguity_deg`` of it); one whose mirror lies 30 degrees away, as neither."""
    _, model = card
    faceless = ModelDatabase([Model("card", model.points, model.descriptors, model.bbox, normals=model.normals)])
    rvec, tvec = card_pose(4.0, 80.0)
    matches = card_matches(model, rvec, tvec)
    support = np.arange(len(model.points))
    near = Hypothesis(0, rvec, tvec, support, 3.0, mirror=np.concatenate(card_pose(-4.0, 80.0)))
    far = Hypothesis(0, rvec, tvec, support, 3.0, mirror=np.concatenate(card_pose(-26.0, 80.0)))
    resolved, faces = resolve_plane_poses([near, far], faceless, matches, None, CAMERA, FINE)
    assert faces == [None] and len(resolved) == 1 and len(resolved[0].mirror) == 0
    assert np.array_equal(resolved[0].rvec, rvec) and np.array_equal(resolved[0].tvec, tvec)


def test_the_face_is_compared_through_a_blur_within_half_a_pixel_of_the_images(card):
    """Cards rendered through Gaussian blurs of 0.5-2 px are compared through a template blurred alike
    (``FaceAlignment.match_blur``), the more the blurrier the image."""
    face, model = card
    rvec, tvec = card_pose(30.0, 90.0)
    matched = []
    for blur in (0.5, 1.0, 1.5, 2.0):
        image = render([Card(7, WIDTH, rvec, tvec, "card", 1.1, 5.0, face)], CAMERA, 3,
                       Nuisance(light=0.15, blur=blur, noise=2.5, jpeg=85, occluders=0)).image
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        matched.append(FaceAlignment(gray, model.faces[0], CAMERA, [np.concatenate([rvec, tvec])]).blur)
        assert abs(matched[-1] - blur) <= 0.5
    assert matched == sorted(matched) and matched[0] < matched[-1]


def test_another_cards_face_decides_neither_pose(card):
    """The poses of card 7 judged with card 8's face: hardly a cell looks like it, so nothing is decided."""
    face, model = card
    other = build_planar_model(card_face(8), WIDTH, "other")
    rvec, tvec = card_pose(35.0, 70.0)
    gray = cv2.cvtColor(scene(face, rvec, tvec), cv2.COLOR_BGR2GRAY)
    assert appearance_evidence(gray, other.faces[0], CAMERA, np.concatenate([rvec, tvec]),
                               mirror_of(model, rvec, tvec)) is None


def test_pinhole_crop_of_a_distorted_image_equals_opencvs_undistortion():
    camera = Camera(600.0, 600.0, 320.0, 240.0, dist=(-0.25, 0.08, 0.001, -0.0005), width=640, height=480)
    rng = np.random.default_rng(2)
    image = cv2.GaussianBlur(rng.integers(0, 255, (480, 640), dtype=np.uint8), (0, 0), 3.0)
    undistorted = cv2.undistort(image, camera.raw_K, camera.dist_coeffs, newCameraMatrix=camera.K)
    crop, held = pinhole_crop(camera, image, 200, 150, 420, 330)
    assert held.all()
    assert np.mean(np.abs(crop.astype(float) - undistorted[150:330, 200:420])) < 0.5
    plain = Camera(600.0, 600.0, 320.0, 240.0, width=640, height=480)
    assert np.array_equal(pinhole_crop(plain, image, 10, 20, 30, 50)[0], image[20:50, 10:30])


def test_keypoint_evidence_of_the_ippe_mirror_is_plane_ambiguitys_evidence(card):
    """The evidence resolve_plane_poses adds to the face's is the fine pass's, for the same two poses."""
    _, model = card
    rvec, tvec = card_pose(35.0, 70.0)
    matches = card_matches(model, rvec, tvec, noise_px=0.5)
    xyz, xy = matches.xyz.astype(np.float64), matches.xy.astype(np.float64)
    rvec, tvec = refine_pose(xyz, xy, CAMERA.K, rvec, tvec, 200)
    evidence, _, mirror = plane_mirror(xyz, xy, CAMERA.K, rvec, tvec, FINE)
    assert mirror is not None and 0 < evidence < float("inf")
    assert keypoint_evidence(xyz, xy, CAMERA.K, np.concatenate([rvec, tvec]), mirror, FINE) == evidence


def test_the_face_alignments_jacobian_is_the_derivative_of_its_residuals(card):
    """On a smooth frame (the scene blurred by 3 px, where the Sobel gradients are the intensities'
    derivative), each column of ``FaceAlignment.linearize``'s Jacobian, a turn applied on the left and a
    translation step, matches central differences of its residuals to 10% (correlation over 0.99). Each
    step moves the face about half a pixel: remap puts its samples on a 1/32 px grid."""
    face, model = card
    rvec, tvec = card_pose(35.0, 120.0)
    gray = cv2.GaussianBlur(cv2.cvtColor(scene(face, rvec, tvec), cv2.COLOR_BGR2GRAY), (0, 0), 3.0)
    alignment = FaceAlignment(gray, model.faces[0], CAMERA, [np.concatenate([rvec, tvec])])
    R = rvec_to_matrix(rvec)
    _, _, J = alignment.linearize(R, tvec)
    for k, eps in enumerate([0.03, 0.03, 0.01, 1e-3, 1e-3, 2e-2]):
        step = np.zeros(6)
        step[k] = eps
        ends = [alignment.linearize(rvec_to_matrix(s * step[:3]) @ R, tvec + s * step[3:])[1] for s in (1, -1)]
        numeric = (ends[0] - ends[1]) / (2 * eps)
        assert np.linalg.norm(J[:, k] - numeric) < 0.1 * np.linalg.norm(numeric), k
        assert np.corrcoef(J[:, k], numeric)[0, 1] > 0.99, k


def test_the_faces_information_puts_the_aligned_position_within_a_few_times_its_error_far_inside_verifications_bound(card):
    """Cards 120 px wide tilted 35 degrees and 70 px tilted 20, each rendered 12 times (independent blur,
    noise, JPEG and light) and aligned on their pixels from the true pose: the position's standard deviation
    ``FaceAlignment.information`` gives (worst direction, median over the renders) is within a factor 4 of
    the aligned positions' rms error from the truth (measured: 2.4 and 0.6; with the cells as the
    independent samples, the print's own mismatch with the image counts as noise), and both are under 0.3%
    of the distance, a seventh of what verification allows (``max_position_sigma``)."""
    face, model = card
    bound = VerificationConfig().max_position_sigma
    for tilt, px in ((35.0, 120.0), (20.0, 70.0)):
        rvec, tvec = card_pose(tilt, px)
        pose = np.concatenate([rvec, tvec])
        error, predicted = [], []
        for seed in range(12):
            gray = cv2.cvtColor(scene(face, rvec, tvec, seed=100 + seed), cv2.COLOR_BGR2GRAY)
            alignment = FaceAlignment(gray, model.faces[0], CAMERA, [pose])
            aligned = alignment.refine(pose)[1]
            error.append(aligned[3:] - tvec)
            predicted.append(np.sqrt(np.linalg.eigvalsh(np.linalg.inv(alignment.information(aligned))[3:, 3:])[-1]))
        error = np.array(error)
        rms = np.sqrt(np.linalg.eigvalsh(error.T @ error / len(error))[-1])
        sigma = np.median(predicted)
        assert 0.25 < sigma / rms < 4.0, (tilt, px, sigma, rms)
        assert max(sigma, rms) < 0.003 * tvec[2] < bound * tvec[2] / 6


def test_turn_per_rvec_takes_a_rotation_vectors_step_to_the_left_turn_it_makes():
    """R(rvec + d) R(rvec)^T, composed by scipy, is the turn ``turn_per_rvec(rvec) @ d`` to first order."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(0)
    for rvec in [np.zeros(3), *rng.normal(0, 1.2, (10, 3))]:
        d = rng.normal(0, 1e-5, 3)
        turn = (Rotation.from_rotvec(rvec + d) * Rotation.from_rotvec(rvec).inv()).as_rotvec()
        assert np.linalg.norm(turn - turn_per_rvec(rvec) @ d) < 1e-4 * np.linalg.norm(d)


def test_a_card_aligned_on_its_pixels_from_its_true_pose_stays_within_a_sixth_of_a_percent_of_its_distance(card):
    """18 renders (60 and 90 px wide, tilted 10-50 degrees, three nuisance seeds each) aligned on the face
    from the true pose: the median position drift is under 0.15% of the distance. Compared up to the face's
    outline, where the camera blurred in what lies beyond it, the same alignments drifted 0.42%
    (``FaceAlignment.within_print``)."""
    face, model = card
    drift = []
    for tilt in (10.0, 30.0, 50.0):
        for px in (60.0, 90.0):
            rvec, tvec = card_pose(tilt, px)
            pose = np.concatenate([rvec, tvec])
            for seed in range(3):
                gray = cv2.cvtColor(scene(face, rvec, tvec, seed=200 + seed), cv2.COLOR_BGR2GRAY)
                aligned = FaceAlignment(gray, model.faces[0], CAMERA, [pose]).refine(pose)[1]
                drift.append(np.linalg.norm(aligned[3:] - tvec) / tvec[2])
    assert np.median(drift) < 0.0015, np.median(drift)
