"""Rendering of textured 3D objects (boxes, cylinders, blobs) into camera images with known poses.

Test inputs for the model builders and their documentation's walkthrough: a ``Box`` is drawn face by face,
each visible face's pixels mapped into its image by its homography (back faces culled; a convex box's
visible faces never overlap), a
``Cylinder`` by inverse mapping, casting each pixel's ray onto the side and the caps, and a ``Blob`` (an
irregular, non-convex lump) by inverse mapping too, each ray's first hit found by sampling and bisection.
Textures are sampled as a camera's pixels see them, each pixel the mean over its footprint
(``sample_texture``): one lookup a pixel would alias artwork printed finer than the pixels. Objects are
drawn far to near (painter's order) over a backdrop. Boxes and cylinders use the builders' model
frames (``common.models.builders``), so a model built from the same textures is in the frame the poses are
given in.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from common.detect.geometry import box_corners, box_faces, rvec_to_matrix


@dataclass
class Box:
    """A box of ``size`` (W, H, D) metres with face images by name (FRONT ... BOTTOM; None: plain grey)."""
    faces: dict
    size: tuple


@dataclass
class Cylinder:
    """A can: ``label`` wraps the side (its width spans the circumference), plain caps of ``cap`` BGR."""
    label: np.ndarray
    radius: float
    height: float
    cap: tuple = (170, 170, 170)


@dataclass
class Blob:
    """A star-shaped lump (a stone, a potato-shaped toy): its surface is r(u) u for unit directions u, where
    r is the radius of the ellipsoid of semi-axes ``axes`` (along x, y, z) times 1 + sum_k a_k max(0, 1 -
    (1 - u . c_k) / w_k)^3, ``bumps`` rows (c_k (3, unit), a_k, w_k): broad bumps (a_k > 0) and dents (a_k <
    0), each reaching out to 1 - cos(angle) = w_k from c_k, large enough for concave parts that hide others.
    ``texture`` wraps it by spherical coordinates (equirectangular): column = longitude, from -z like a
    can's label (``common.models.builders.label_point``), row = angle from -y (the top). ``bound``: the
    radius of a sphere about the origin that holds it."""
    texture: np.ndarray
    axes: tuple
    bumps: np.ndarray
    bound: float = field(init=False)

    def __post_init__(self):
        u = sphere_directions(4000)  # r is smooth: its maximum over these is within 1% of the true one
        self.bound = float(1.02 * blob_radius(self, u).max())


@dataclass
class Placement:
    """One object in a scene and its pose (model frame to camera frame)."""
    shape: Box | Cylinder | Blob
    rvec: np.ndarray
    tvec: np.ndarray


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, -1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The pose (rvec, tvec) of a camera at ``eye`` looking at ``target`` with image-up towards ``up``."""
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, np.float64), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    return cv2.Rodrigues(R)[0].reshape(3), -R @ eye


def face_homography(K: np.ndarray, R: np.ndarray, t: np.ndarray, centre: np.ndarray, right: np.ndarray,
                    down: np.ndarray, extent: tuple, shape: tuple) -> np.ndarray:
    """Homography from a face image's pixels (centres at integers) to camera pixels."""
    h, w = shape[:2]
    ew, eh = extent
    A = np.array([[ew / w, 0, (0.5 / w - 0.5) * ew], [0, eh / h, (0.5 / h - 0.5) * eh], [0, 0, 1.0]])
    P = np.column_stack([R @ right, R @ down, R @ centre + t])
    return K @ P @ A


def map_derivative(m: np.ndarray, valid: np.ndarray, axis: int, period: float | None) -> np.ndarray:
    """The derivative of texture coordinate map ``m`` along image ``axis`` (texels a pixel): the mean of the
    differences to the previous and the next pixel, of those two that are ``valid`` with it (0 where
    neither is); ``period``: the coordinate wraps."""
    m, valid = np.moveaxis(m, axis, 0), np.moveaxis(valid, axis, 0)
    step = m[1:] - m[:-1]
    if period is not None:
        step = (step + period / 2) % period - period / 2
    both = valid[1:] & valid[:-1]
    step = np.where(both, step, 0.0)
    none, no = np.zeros_like(m[:1]), np.zeros_like(valid[:1])
    total = np.concatenate([step, none]) + np.concatenate([none, step])  # to the next and from the previous
    count = np.concatenate([both, no]).astype(np.float64) + np.concatenate([no, both])
    return np.moveaxis(total / np.maximum(count, 1.0), 0, axis)


def sample_texture(texture: np.ndarray, map_u: np.ndarray, map_v: np.ndarray, valid: np.ndarray,
                   wrap_u: bool = False, max_taps: int = 4) -> np.ndarray:
    """``texture`` (H, W, 3) looked up at texel coordinates ``map_u``, ``map_v`` (OpenCV's: texel centres at
    integers; one pair a pixel) as each pixel's mean over its footprint, not at its centre alone.

    The footprint is the pixel's image in the texture, its sides the maps' derivatives along x and y
    (``map_derivative``, over the ``valid`` pixels). Anisotropic mip-mapping (as GPUs filter textures):
    ``max_taps`` lookups at most along the longer side, each from the level of a Gaussian pyramid
    (``cv2.pyrDown``) whose texels are the longer side over the lookups, blended linearly between levels.
    ``wrap_u``: u wraps around (a label, a blob's longitude). Returns (h, w, 3) float32."""
    period = float(texture.shape[1]) if wrap_u else None
    ux, uy = map_derivative(map_u, valid, 1, period), map_derivative(map_u, valid, 0, period)
    vx, vy = map_derivative(map_v, valid, 1, None), map_derivative(map_v, valid, 0, None)
    lx, ly = np.hypot(ux, vx), np.hypot(uy, vy)
    x_longer = lx >= ly
    major, minor = np.maximum(lx, ly), np.maximum(np.minimum(lx, ly), 1e-6)
    taps = int(np.clip(np.ceil(np.max(np.where(valid, major / minor, 1.0), initial=1.0)), 1, max_taps))
    level = np.log2(np.maximum(major / taps, 1.0))
    du, dv = np.where(x_longer, ux, uy), np.where(x_longer, vx, vy)  # the longer side, in level-0 texels
    pyramid = [texture]
    while pyramid[-1].shape[0] > 2 and pyramid[-1].shape[1] > 2 and len(pyramid) <= np.max(level, initial=0.0):
        pyramid.append(cv2.pyrDown(pyramid[-1]))
    level = np.minimum(level, len(pyramid) - 1)
    border = cv2.BORDER_WRAP if wrap_u else cv2.BORDER_REPLICATE
    out = np.zeros(map_u.shape + (3,), np.float32)
    for k, tex in enumerate(pyramid):
        weight = np.clip(1.0 - np.abs(level - k), 0.0, 1.0).astype(np.float32)
        if not weight.any():
            continue
        sx, sy = tex.shape[1] / texture.shape[1], tex.shape[0] / texture.shape[0]
        taken = np.zeros_like(out)
        for j in range(taps):
            o = (j + 0.5) / taps - 0.5
            mu = ((map_u + o * du + 0.5) * sx - 0.5).astype(np.float32)
            mv = ((map_v + o * dv + 0.5) * sy - 0.5).astype(np.float32)
            taken += cv2.remap(tex, mu, mv, cv2.INTER_LINEAR, borderMode=border).astype(np.float32)
        out += weight[..., None] * taken / taps
    return out


def render_box(K: np.ndarray, size: tuple[int, int], placement: Placement) -> tuple[np.ndarray, np.ndarray]:
    """The box's colour layer and coverage (0..1) in an image of ``size`` (width, height)."""
    R, t = rvec_to_matrix(placement.rvec), np.asarray(placement.tvec, np.float64)
    colour = np.zeros((size[1], size[0], 3), np.float32)
    alpha = np.zeros((size[1], size[0]), np.float32)
    for name, (centre, right, down, extent) in box_faces(placement.shape.size).items():
        normal = np.cross(down, right)
        if np.dot(R @ normal, R @ centre + t) >= 0:  # back face
            continue
        texture = placement.shape.faces.get(name)
        if texture is None:
            texture = np.full((8, 8, 3), 128, np.uint8)
        H = face_homography(K, R, t, centre, right, down, extent, texture.shape)
        mask = cv2.warpPerspective(np.ones(texture.shape[:2], np.float32), H, size, flags=cv2.INTER_LINEAR)
        rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
        if len(rows) == 0:
            continue
        y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        v, u = np.mgrid[y0:y1, x0:x1].astype(np.float64)
        back = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(H).T  # pixel -> texel (homogeneous)
        map_u, map_v = back[..., 0] / back[..., 2], back[..., 1] / back[..., 2]
        inside = mask[y0:y1, x0:x1] > 0
        colour[y0:y1, x0:x1] += sample_texture(texture, map_u, map_v, inside) * mask[y0:y1, x0:x1, None]
        alpha += mask
    return colour / np.maximum(alpha, 1e-6)[..., None], np.clip(alpha, 0, 1)


def ray_cylinder(origin: np.ndarray, dirs: np.ndarray, radius: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of rays (origin (3,), dirs (N, 3), model frame) on a closed cylinder about y.

    Returns the hit points (N, 3) and a code per ray: 0 miss, 1 side, 2 cap.
    """
    ox, oy, oz = origin
    dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    a = dx * dx + dz * dz
    b = 2 * (ox * dx + oz * dz)
    c = ox * ox + oz * oz - radius * radius
    disc = b * b - 4 * a * c
    s_side = (-b - np.sqrt(np.maximum(disc, 0))) / np.maximum(2 * a, 1e-12)
    s_side = np.where((disc >= 0) & (s_side > 0) & (np.abs(oy + s_side * dy) <= height / 2), s_side, np.inf)
    cap_y = -height / 2 if oy < 0 else height / 2
    s_cap = (cap_y - oy) / np.where(np.abs(dy) < 1e-12, 1e-12, dy)
    r2 = (ox + s_cap * dx) ** 2 + (oz + s_cap * dz) ** 2
    s_cap = np.where((s_cap > 0) & (r2 <= radius * radius) & (abs(oy) > height / 2), s_cap, np.inf)
    s = np.minimum(s_side, s_cap)
    code = np.where(np.isinf(s), 0, np.where(s_side <= s_cap, 1, 2))
    points = origin[None, :] + np.where(np.isinf(s), 0, s)[:, None] * dirs
    return points, code


def render_cylinder(K: np.ndarray, size: tuple[int, int], placement: Placement) -> tuple[np.ndarray, np.ndarray]:
    """The can's colour layer and coverage in an image of ``size`` (width, height), one ray per pixel."""
    can: Cylinder = placement.shape
    R, t = rvec_to_matrix(placement.rvec), np.asarray(placement.tvec, np.float64)
    x0, y0, x1, y1 = cylinder_window(K, R, t, can, size)
    if x1 <= x0 or y1 <= y0:  # out of the frame
        return np.zeros((size[1], size[0], 3), np.float32), np.zeros((size[1], size[0]), np.float32)
    v, u = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    rays = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1], np.ones(u.size)], axis=1)
    points, code = ray_cylinder(-R.T @ t, rays @ R, can.radius, can.height)
    hl, wl = can.label.shape[:2]
    angle = np.arctan2(points[:, 0], -points[:, 2])
    map_u = ((angle + np.pi) / (2 * np.pi) * wl - 0.5).reshape(u.shape)
    map_v = ((points[:, 1] / can.height + 0.5) * hl - 0.5).reshape(u.shape)
    code = code.reshape(u.shape)
    side = sample_texture(can.label, map_u, map_v, code == 1, wrap_u=True)
    colour = np.zeros((size[1], size[0], 3), np.float32)
    alpha = np.zeros((size[1], size[0]), np.float32)
    colour[y0:y1, x0:x1] = np.where((code == 2)[..., None], np.array(can.cap, np.float32), side)
    alpha[y0:y1, x0:x1] = code > 0
    return colour, alpha


def cylinder_window(K: np.ndarray, R: np.ndarray, t: np.ndarray, can: Cylinder, size: tuple[int, int]) -> tuple:
    """The pixel rectangle (x0, y0, x1, y1) holding the can's image (``box_window`` of its bounding box)."""
    return box_window(K, R, t, (can.radius, can.height / 2, can.radius), size)


def box_window(K: np.ndarray, R: np.ndarray, t: np.ndarray, half: tuple, size: tuple[int, int]) -> tuple:
    """The pixel rectangle (x0, y0, x1, y1) holding the image of what lies inside the box of half sizes
    ``half`` about the model origin: that box's projection, or the whole image when part of it is behind
    the camera."""
    hx, hy, hz = half
    corners = np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)]) @ R.T + t
    if np.any(corners[:, 2] <= 1e-6):
        return 0, 0, size[0], size[1]
    uv = corners[:, :2] / corners[:, 2:] * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]]
    x0, y0 = np.clip(np.floor(uv.min(0)).astype(int) - 1, 0, size)
    x1, y1 = np.clip(np.ceil(uv.max(0)).astype(int) + 2, 0, size)
    return x0, y0, max(x0, x1), max(y0, y1)


def blob_radius(blob: Blob, u: np.ndarray) -> np.ndarray:
    """The blob's radius r(u) (N,) along unit directions ``u`` (N, 3)."""
    ellipsoid = 1.0 / np.sqrt(((u / np.asarray(blob.axes, np.float64)) ** 2).sum(1))
    c, a, w = blob.bumps[:, :3], blob.bumps[:, 3], blob.bumps[:, 4]
    x = np.maximum(1.0 - (1.0 - u @ c.T) / w, 0.0)
    return ellipsoid * (1.0 + (x * x * x) @ a)


def blob_field(blob: Blob, p: np.ndarray) -> np.ndarray:
    """f(p) = |p| - r(p / |p|) for points ``p`` (N, 3): negative inside the blob, zero on its surface."""
    norm = np.maximum(np.sqrt(np.einsum("ij,ij->i", p, p)), 1e-12)
    return norm - blob_radius(blob, p / norm[:, None])


def sphere_directions(count: int) -> np.ndarray:
    """``count`` unit vectors spread evenly over the sphere (a Fibonacci lattice; none along +-y)."""
    y = 1.0 - (2 * np.arange(count) + 1.0) / count
    a = np.pi * (3.0 - np.sqrt(5.0)) * np.arange(count)
    r = np.sqrt(1.0 - y * y)
    return np.column_stack([r * np.cos(a), y, r * np.sin(a)])


def blob_surface(blob: Blob, count: int = 40000) -> np.ndarray:
    """``count`` points (N, 3) spread over the blob's surface (by direction): its exact shape, densely."""
    u = sphere_directions(count)
    return u * blob_radius(blob, u)[:, None]


def ray_blob(origin: np.ndarray, dirs: np.ndarray, blob: Blob, samples: int = 24, steps: int = 14,
             chunk: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """First hit of rays (origin (3,), dirs (N, 3), model frame) on the blob: ``samples`` points along each
    ray's chord through the bounding sphere, the first sign change of ``blob_field`` bisected ``steps``
    times (a non-convex surface can be hit, left and hit again: the first hit is the one seen). A part that
    a ray crosses over less than one sample spacing (the chord / ``samples``, a few millimetres: a graze
    a fraction of a millimetre deep, at an outline) can be missed.

    Returns the hit points (N, 3) and a hit mask (N,)."""
    origin, dirs = np.asarray(origin, np.float64), np.asarray(dirs, np.float64)
    bound = blob.bound
    a, b = (dirs ** 2).sum(1), 2 * dirs @ origin
    disc = b * b - 4 * a * (origin @ origin - bound * bound)
    root = np.sqrt(np.maximum(disc, 0))
    near, far = np.maximum((-b - root) / (2 * a), 0.0), (-b + root) / (2 * a)
    points, hit = np.zeros((len(dirs), 3)), np.zeros(len(dirs), bool)
    rows = np.nonzero((disc > 0) & (far > 0))[0]
    frac = np.linspace(0.0, 1.0, samples)
    for start in range(0, len(rows), chunk):
        r = rows[start:start + chunk]
        d, s0, s1 = dirs[r], near[r], far[r]
        s = s0[:, None] + (s1 - s0)[:, None] * frac[None, :]
        inside = blob_field(blob, (origin + s[..., None] * d[:, None, :]).reshape(-1, 3)).reshape(s.shape) <= 0
        found = inside.any(1)
        first = np.argmax(inside, axis=1)[found]
        r, d, s = r[found], d[found], s[found]
        lo, hi = s[np.arange(len(r)), np.maximum(first - 1, 0)], s[np.arange(len(r)), first]
        for _ in range(steps):
            mid = (lo + hi) / 2
            out = blob_field(blob, origin + mid[:, None] * d) > 0
            lo, hi = np.where(out, mid, lo), np.where(out, hi, mid)
        points[r] = origin + ((lo + hi) / 2)[:, None] * d
        hit[r] = True
    return points, hit


def render_blob(K: np.ndarray, size: tuple[int, int], placement: Placement) -> tuple[np.ndarray, np.ndarray]:
    """The blob's colour layer and coverage in an image of ``size`` (width, height), one ray per pixel
    within its bounding sphere's window."""
    blob: Blob = placement.shape
    R, t = rvec_to_matrix(placement.rvec), np.asarray(placement.tvec, np.float64)
    x0, y0, x1, y1 = box_window(K, R, t, (blob.bound,) * 3, size)
    colour = np.zeros((size[1], size[0], 3), np.float32)
    alpha = np.zeros((size[1], size[0]), np.float32)
    if x1 <= x0 or y1 <= y0:  # out of the frame
        return colour, alpha
    v, u = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    rays = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1], np.ones(u.size)], axis=1)
    points, hit = ray_blob(-R.T @ t, rays @ R, blob)
    hb, wb = blob.texture.shape[:2]
    unit = points / np.maximum(np.linalg.norm(points, axis=1), 1e-12)[:, None]
    map_u = ((np.arctan2(unit[:, 0], -unit[:, 2]) + np.pi) / (2 * np.pi) * wb - 0.5).reshape(u.shape)
    map_v = np.clip(np.arccos(np.clip(-unit[:, 1], -1, 1)) / np.pi * hb - 0.5, 0, hb - 1).reshape(u.shape)
    colour[y0:y1, x0:x1] = sample_texture(blob.texture, map_u, map_v, hit.reshape(u.shape), wrap_u=True)
    alpha[y0:y1, x0:x1] = hit.reshape(u.shape)
    return colour, alpha


def render_solid(K: np.ndarray, size: tuple[int, int], placement: Placement) -> tuple[np.ndarray, np.ndarray]:
    """The colour layer and coverage of one box, can or blob (``render_box``, ``render_cylinder``, ``render_blob``)."""
    draw = {Box: render_box, Cylinder: render_cylinder, Blob: render_blob}[type(placement.shape)]
    return draw(K, size, placement)


def render_objects(K: np.ndarray, backdrop: np.ndarray, placements: list[Placement], seed: int = 0,
                   noise: float = 2.0) -> np.ndarray:
    """``backdrop`` (BGR) with the objects drawn far to near, plus Gaussian pixel noise."""
    size = (backdrop.shape[1], backdrop.shape[0])
    img = backdrop.astype(np.float32)
    for p in sorted(placements, key=lambda p: -float(np.linalg.norm(p.tvec))):
        colour, alpha = render_solid(K, size, p)
        img = img * (1 - alpha[..., None]) + colour * alpha[..., None]
    if noise > 0:
        img += np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def orbit_poses(count: int, distance: float, elevations_deg: tuple = (25.0, 45.0), target=(0.0, 0.0, 0.0),
                seed: int = 0, roll_deg: float = 0.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` camera poses around ``target`` (model frame, y down: cameras above have negative y),
    spread over the given elevations and evenly in azimuth, with a little seeded jitter; each turned about
    its optical axis by a normal draw of ``roll_deg`` degrees' deviation (a phone held by hand is not level;
    drawn from a stream of its own, so the rest does not depend on it)."""
    rng = np.random.default_rng(seed)
    rolls = np.radians(np.random.default_rng([seed, 1]).normal(0.0, roll_deg, count))
    poses = []
    for i in range(count):
        azimuth = 2 * np.pi * i / count + rng.uniform(-0.05, 0.05)
        elevation = np.radians(elevations_deg[i % len(elevations_deg)] + rng.uniform(-3, 3))
        d = distance * rng.uniform(0.9, 1.1)
        eye = np.asarray(target) + d * np.array([np.sin(azimuth) * np.cos(elevation), -np.sin(elevation),
                                                 -np.cos(azimuth) * np.cos(elevation)])
        rvec, tvec = look_at(eye, np.asarray(target, np.float64))
        roll = rvec_to_matrix(np.array([0.0, 0.0, rolls[i]]))
        poses.append((cv2.Rodrigues(roll @ rvec_to_matrix(rvec))[0].reshape(3), roll @ tvec))
    return poses


def table_texture(seed: int, size_px: int, side: float, markers: tuple = (), marker_side: float = 0.04,
                  dictionary: int = cv2.aruco.DICT_4X4_50) -> np.ndarray:
    """A square feature-rich table top of ``side`` metres, with ArUco markers (id, (x, z) centre metres
    from the table centre, upright as seen from -z) printed on white borders."""
    from common.scenes.synthetic import card_texture
    img = card_texture(seed, size_px, size_px)
    px = size_px / side
    aruco = cv2.aruco.getPredefinedDictionary(dictionary)
    for marker_id, (x, z) in markers:
        n = int(round(marker_side * px))
        pad = n // 4
        tile = np.full((n + 2 * pad, n + 2 * pad), 255, np.uint8)
        tile[pad:pad + n, pad:pad + n] = cv2.aruco.generateImageMarker(aruco, marker_id, n)
        u0 = int(round((x + side / 2) * px - tile.shape[1] / 2))
        v0 = int(round((side / 2 - z) * px - tile.shape[0] / 2))
        img[v0:v0 + tile.shape[0], u0:u0 + tile.shape[1]] = tile[..., None]
    return img


def tabletop_photo(K: np.ndarray, size: tuple[int, int], placement: Placement, table: np.ndarray, side: float,
                   floor_y: float, seed: int = 0, noise: float = 2.0) -> np.ndarray:
    """A photo of one object standing on a square table top (texture ``table``, ``side`` metres, centred
    under the model origin in the plane y = ``floor_y`` of the model frame, seen from above like a
    box's TOP: columns along +x, rows along -z)."""
    from common.scenes.synthetic import CardPlacement, background, render_scene
    R, t = rvec_to_matrix(placement.rvec), np.asarray(placement.tvec, np.float64)
    table_in_model = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    card = CardPlacement(table, side, cv2.Rodrigues(R @ table_in_model)[0].reshape(3),
                         R @ np.array([0.0, floor_y, 0.0]) + t)
    backdrop = render_scene(K, size, [card], seed=seed, noise=0.0, backdrop=background(seed, *size))
    return render_objects(K, backdrop, [placement], seed=seed, noise=noise)


def model_views(points: np.ndarray, bbox: np.ndarray, title: str, panel: int = 360) -> np.ndarray:
    """A 2 x 2 sheet of a model's points (N, 3) seen from the front (-z), the right (+x), the top (-y)
    and obliquely, each with its bounding box, coloured by height (y)."""
    lo, hi = np.asarray(bbox, np.float64)
    centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    f = panel * 1.6
    K = np.array([[f, 0, panel / 2 - 0.5], [0, f, panel / 2 - 0.5], [0, 0, 1.0]])
    corners = box_corners(np.stack([lo, hi]))
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
    y = (points[:, 1] - lo[1]) / max(hi[1] - lo[1], 1e-9)
    colours = cv2.applyColorMap(np.clip(y * 255, 0, 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO)
    views = {"front": (0, 0, -1), "right": (1, 0, 0), "top": (0, -1, -1e-3), "oblique": (0.6, -0.5, -0.8)}
    panels = []
    for name, direction in views.items():
        d = np.asarray(direction, np.float64)
        rvec, tvec = look_at(centre + 3.2 * radius * d / np.linalg.norm(d), centre)
        R = rvec_to_matrix(rvec)
        img = np.full((panel, panel, 3), 255, np.uint8)
        uv = cv2.projectPoints(corners, rvec, tvec, K, None)[0].reshape(-1, 2)
        for i, j in edges:
            cv2.line(img, tuple(np.rint(uv[i]).astype(int)), tuple(np.rint(uv[j]).astype(int)), (160, 160, 160), 1,
                     cv2.LINE_AA)
        depth = points @ R[2]
        order = np.argsort(-depth)  # far first
        p = cv2.projectPoints(points[order].astype(np.float64), rvec, tvec, K, None)[0].reshape(-1, 2)
        for (u, v), c in zip(np.rint(p).astype(int), colours[order, 0]):
            cv2.circle(img, (int(u), int(v)), 2, tuple(int(x) for x in c), -1)
        cv2.putText(img, name, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(img)
    sheet = np.vstack([np.hstack(panels[:2]), np.hstack(panels[2:])])
    size = " x ".join(f"{v:.3f}" for v in hi - lo)
    cv2.putText(sheet, f"{title}: {len(points)} points, {size} m", (8, sheet.shape[0] - 10),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return sheet


@dataclass
class Plane:
    """A textured rectangle: ``origin`` its centre, ``u`` and ``v`` unit axes along the texture's columns
    and rows, ``extent`` (along u, along v) metres (model frame of the scene)."""
    texture: np.ndarray
    origin: tuple
    u: tuple
    v: tuple
    extent: tuple


def render_plane(K: np.ndarray, size: tuple[int, int], R: np.ndarray, t: np.ndarray,
                 plane: Plane) -> tuple[np.ndarray, np.ndarray]:
    """The plane's colour layer and coverage, one ray per pixel (so a plane reaching behind the camera,
    like a floor, is drawn right)."""
    w, h = size
    v_px, u_px = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u_px.ravel() - K[0, 2]) / K[0, 0], (v_px.ravel() - K[1, 2]) / K[1, 1], np.ones(u_px.size)], 1)
    dirs = rays @ R  # model frame
    eye = -R.T @ t
    o, u, v = (np.asarray(a, np.float64) for a in (plane.origin, plane.u, plane.v))
    n = np.cross(u, v)
    denom = dirs @ n
    s = ((o - eye) @ n) / np.where(np.abs(denom) < 1e-12, 1e-12, denom)
    hit = eye + s[:, None] * dirs - o
    a, b = hit @ u / plane.extent[0] + 0.5, hit @ v / plane.extent[1] + 0.5
    inside = (s > 0) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
    th, tw = plane.texture.shape[:2]
    map_u = (a * tw - 0.5).reshape(h, w).astype(np.float32)
    map_v = (b * th - 0.5).reshape(h, w).astype(np.float32)
    colour = cv2.remap(plane.texture, map_u, map_v, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
    return colour, inside.reshape(h, w).astype(np.float32)


def room_photo(K: np.ndarray, size: tuple[int, int], rvec: np.ndarray, tvec: np.ndarray, planes: list[Plane],
               objects: list[tuple], seed: int = 0, noise: float = 2.0, gain: float = 1.0) -> np.ndarray:
    """A photo taken from the camera pose (rvec, tvec: scene to camera) of ``planes`` (floor, walls: drawn
    first, in order) and ``objects`` ((shape, rvec, tvec) in the scene frame), with brightness ``gain``."""
    R, t = rvec_to_matrix(rvec), np.asarray(tvec, np.float64)
    img = np.full((size[1], size[0], 3), 90.0, np.float32)
    for plane in planes:
        colour, alpha = render_plane(K, size, R, t, plane)
        img = img * (1 - alpha[..., None]) + colour * alpha[..., None]
    placements = [Placement(shape, cv2.Rodrigues(R @ rvec_to_matrix(r))[0].reshape(3), R @ np.asarray(p, float) + t)
                  for shape, r, p in objects]
    return render_objects(K, np.clip(img * gain, 0, 255).astype(np.uint8), placements, seed=seed, noise=noise)
