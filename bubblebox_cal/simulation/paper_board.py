"""A real-looking printed board: paper with a white margin, held against a dark backing, as a tank camera sees it.

The virtual tank's `render.render_board_view` draws an ideal plate (pattern + half a square of white). Real
sessions look otherwise, and detectors fail on what differs: the white paper margin is narrow and ends against
a dark backing (a row of pseudo-squares a detector can take for part of the grid), the print has texture and
uneven ink, glossy paper throws a glare spot, the light falls off across the board and the board is out of
focus. `render_paper_view` renders those, through any `Camera` (in air or behind a flat/dome port):

- board frame as `targets.py` (metres, origin at the grid's top-left outer corner, square (0, 0) black);
- the paper extends `margin_m` beyond the grid on every side, the backing `backing_m` beyond the paper;
- rays that miss the backing see the surround (the lab in air, the tank in water);
- per sub-pixel ray (`supersample`^2 per pixel) the exact ray-plane intersection (`Camera.backproject_valid`),
  box-filtered; then defocus (Gaussian, px), read noise, 8 bits.

Ground truth (`render.corner_ground_truth`) is the forward projection of the corners: independent of the image.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from bubblebox_cal.calibration.targets import Board
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.simulation.render import apply_sensor, corner_ground_truth


@dataclasses.dataclass(frozen=True)
class PaperLook:
    """Appearance of a printed board (radiance as a fraction of full scale; lengths in metres, board frame).

    `texture`: relative amplitude of the paper/printing texture (grain ~1 mm, blotches ~1 cm).
    `uneven`: relative drop of the light across the board (a linear gradient along `uneven_angle_rad`).
    `glare`: radiance added at the centre of a specular spot of radius `glare_radius_m` at `glare_at`
    (fractions of the grid's width and height); glossy paper saturates there.
    `defocus_px`: Gaussian sigma (px) of the blur; `noise`: read noise, 8-bit digital numbers.
    """
    margin_m: float = 0.010
    backing_m: float = 0.08
    paper: float = 0.78
    ink: float = 0.08
    backing: float = 0.05
    surround: float = 0.30
    texture: float = 0.04
    uneven: float = 0.0
    uneven_angle_rad: float = 0.0
    glare: float = 0.0
    glare_at: tuple[float, float] = (0.5, 0.5)
    glare_radius_m: float = 0.03
    defocus_px: float = 0.0
    noise: float = 1.5


def _bbox(camera: Camera, camera_from_board: np.ndarray, ext: tuple[float, float, float, float]):
    """Pixel rows/columns that can see the rectangle `ext` (board frame): bounding box of its projected
    outline, 3 px margin; the whole image if part of the outline has no projection."""
    H, W = camera.height, camera.width
    x0, x1, y0, y1 = ext
    t = np.linspace(0.0, 1.0, 48)
    xs = np.concatenate([x0 + (x1 - x0) * t, np.full(48, x1), x1 - (x1 - x0) * t, np.full(48, x0)])
    ys = np.concatenate([np.full(48, y0), y0 + (y1 - y0) * t, np.full(48, y1), y1 - (y1 - y0) * t])
    px, ok = camera.project_valid(poses.transform(camera_from_board, np.stack([xs, ys, 0 * xs], 1)),
                                  check_image=False)
    if not np.all(ok):
        return 0, H, 0, W
    c0, c1 = (int(np.clip(v, 0, W)) for v in (np.floor(px[:, 0].min()) - 3, np.ceil(px[:, 0].max()) + 4))
    r0, r1 = (int(np.clip(v, 0, H)) for v in (np.floor(px[:, 1].min()) - 3, np.ceil(px[:, 1].max()) + 4))
    return r0, r1, c0, c1


RAY_STEP = 4  # sub-pixel samples between exact back-projections; bilinear in between (smooth: < 1e-3 px)


def _interp_matrix(n: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Node indices (0, step, ..., covering n - 1) and the (n, nodes) linear-interpolation matrix."""
    nodes = np.arange(0, n, step)
    if nodes[-1] != n - 1:
        nodes = np.r_[nodes, n - 1]
    j = np.arange(n)
    k = np.minimum(np.searchsorted(nodes, j, side="right") - 1, len(nodes) - 2) if len(nodes) > 1 else \
        np.zeros(n, int)
    W = np.zeros((n, len(nodes)))
    if len(nodes) == 1:
        W[:, 0] = 1.0
        return nodes, W
    t = (j - nodes[k]) / (nodes[k + 1] - nodes[k])
    W[j, k] = 1 - t
    W[j, k + 1] = t
    return nodes, W


def _board_coordinates(camera: Camera, T: np.ndarray, u: np.ndarray, v: np.ndarray, ext):
    """Board-plane coordinates X, Y (m) of the rays of sub-pixels u (columns) x v (rows), flattened, and
    whether each ray hits the rectangle `ext`. Exact back-projection (lens + housing) every RAY_STEP samples,
    bilinear interpolation of the plane coordinates in between."""
    ni, Wu = _interp_matrix(len(u), RAY_STEP)
    nj, Wv = _interp_matrix(len(v), RAY_STEP)
    uu, vv = np.meshgrid(u[ni], v[nj])
    o, d, ok = camera.backproject_valid(np.stack([uu.ravel(), vv.ravel()], 1))
    board_from_camera = poses.invert(T)
    R, t = board_from_camera[:3, :3], board_from_camera[:3, 3]
    ob = o @ R.T + t
    db = d @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -ob[:, 2] / db[:, 2]
        Xc = ob[:, 0] + lam * db[:, 0]
        Yc = ob[:, 1] + lam * db[:, 1]
    good = ok & (lam > 0) & np.isfinite(Xc) & np.isfinite(Yc)
    shape = (len(nj), len(ni))
    Xc = np.where(good, Xc, 1e3).reshape(shape)
    Yc = np.where(good, Yc, 1e3).reshape(shape)
    X = (Wv @ Xc @ Wu.T).ravel()
    Y = (Wv @ Yc @ Wu.T).ravel()
    valid = (Wv @ good.reshape(shape).astype(float) @ Wu.T).ravel() > 0.999
    hit = valid & (X >= ext[0]) & (X <= ext[1]) & (Y >= ext[2]) & (Y <= ext[3])
    return np.where(hit, X, 0.0), np.where(hit, Y, 0.0), hit


def _texture_field(seed: int, ext, res_m: float = 0.001) -> tuple[np.ndarray, float, float]:
    """A zero-mean unit-ish random field over the backing's extent: fine grain plus blotches."""
    import cv2

    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = ext
    w, h = int(np.ceil((x1 - x0) / res_m)) + 2, int(np.ceil((y1 - y0) / res_m)) + 2
    fine = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 0.7)
    coarse = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 10.0)
    f = fine / max(float(fine.std()), 1e-6) * 0.6 + coarse / max(float(coarse.std()), 1e-6) * 0.8
    return f.astype(np.float32), x0, y0


def render_paper_view(camera: Camera, camera_from_board, board: Board, look: PaperLook | None = None, *,
                      supersample: int = 2, seed: int = 0):
    """Render one view of a printed checkerboard on paper against a dark backing.

    Returns (image uint8 (H, W), corners_px (n, 2), visible (n,)) as `render.render_board_view`.
    """
    import cv2

    look = look or PaperLook()
    T = poses.check_pose(camera_from_board, "camera_from_board")
    s = int(supersample)
    H, W = camera.height, camera.width
    gw, gh = board.size_m
    m, bk = look.margin_m, look.margin_m + look.backing_m
    ext = (-bk, gw + bk, -bk, gh + bk)
    radiance = np.full((H, W), look.surround, np.float32)
    r0, r1, c0, c1 = _bbox(camera, T, ext)
    if r1 > r0 and c1 > c0:
        u = (np.arange(c0 * s, c1 * s) + 0.5) / s - 0.5
        v = (np.arange(r0 * s, r1 * s) + 0.5) / s - 0.5
        X, Y, hit = _board_coordinates(camera, T, u, v, ext)
        on_paper = (X >= -m) & (X <= gw + m) & (Y >= -m) & (Y <= gh + m)
        in_grid = (X >= 0) & (X < gw) & (Y >= 0) & (Y < gh)
        sq = board.square_size
        black = in_grid & (((np.floor(X / sq) + np.floor(Y / sq)) % 2) == 0)
        field, fx0, fy0 = _texture_field(seed, ext)
        shape2 = (len(v), len(u))
        tex = cv2.remap(field, ((X - fx0) / 0.001).astype(np.float32).reshape(shape2),
                        ((Y - fy0) / 0.001).astype(np.float32).reshape(shape2), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REFLECT).reshape(-1)
        val = np.where(on_paper, np.where(black, look.ink, look.paper), look.backing).astype(np.float64)
        val *= 1.0 + look.texture * tex * np.where(black, 2.0, 1.0)  # ink coverage varies more than paper
        if look.uneven:
            a = look.uneven_angle_rad
            proj = ((X - gw / 2) * np.cos(a) + (Y - gh / 2) * np.sin(a)) / max(gw, gh)
            val *= 1.0 - look.uneven * (proj + 0.5)
        if look.glare:
            gx, gy = look.glare_at[0] * gw, look.glare_at[1] * gh
            val += on_paper * look.glare * np.exp(-((X - gx) ** 2 + (Y - gy) ** 2) / (2 * look.glare_radius_m ** 2))
        val = np.where(hit, val, look.surround).astype(np.float32).reshape(len(v), len(u))
        radiance[r0:r1, c0:c1] = cv2.resize(val, (c1 - c0, r1 - r0), interpolation=cv2.INTER_AREA) if s > 1 else val
    rng = np.random.default_rng(seed + 1)
    image = apply_sensor(np.clip(radiance, 0, 1), blur_sigma_px=look.defocus_px, noise_sigma=look.noise, rng=rng)
    corners, visible = corner_ground_truth(camera, T, board)
    return image, corners, visible


def tank_camera(medium: str = "air") -> Camera:
    """A 1440 x 1080 tank camera as in the pool data set of issue 21: f 2416 px in air, mild barrel distortion;
    `medium` "water": behind a 3.75 mm glass dome of inner radius 43.552 mm, decentred (+1.16, -1.34, -5.26) mm
    (camera frame), in fresh water at 20 °C."""
    from bubblebox_cal.geometry.housings.dome import DomePort
    from bubblebox_cal.geometry.lenses.models import LensModel
    from bubblebox_cal.simulation.default_cameras import BOROSILICATE_INDEX, TANK_WATER_INDEX

    lens = LensModel("OPENCV", (2416.0, 2416.0, 722.0, 538.0, -0.09, 0.12, 0.0, 0.0), 1440, 1080)
    if medium == "air":
        return Camera(lens)
    if medium != "water":
        raise ValueError(f"medium must be 'air' or 'water', got {medium!r}")
    dome = DomePort((1.16e-3, -1.34e-3, -5.26e-3), 0.043552, 0.00375, BOROSILICATE_INDEX, TANK_WATER_INDEX)
    return Camera(lens, dome)


def held_board_poses(camera: Camera, board: Board, n: int, *, distance=(0.9, 1.3), max_tilt_deg: float = 40.0,
                     max_spin_deg: float = 20.0, turned: bool = False, seed: int = 0) -> list[np.ndarray]:
    """`n` `camera_from_board` poses of a hand-held board fully in view: centre at `distance` (m, along the
    view ray), tilted up to `max_tilt_deg`, spun in its plane up to `max_spin_deg` (+90° if `turned`), with
    every grid corner (and the paper's corners) at least 20 px inside the image."""
    rng = np.random.default_rng(seed)
    gw, gh = board.size_m
    out = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 200 * n:
            raise RuntimeError("cannot place the board fully in view; lower the distance range")
        z = rng.uniform(*distance)
        px = np.array([rng.uniform(0.3, 0.7) * camera.width, rng.uniform(0.3, 0.7) * camera.height])
        _, d, ok = camera.backproject_valid(px[None])
        if not ok[0]:
            continue
        centre = d[0] / d[0][2] * z
        tilt = np.radians(rng.uniform(0, max_tilt_deg))
        az = rng.uniform(0, 2 * np.pi)
        spin = np.radians(rng.uniform(-max_spin_deg, max_spin_deg) + (90.0 if turned else 0.0))
        axis = np.array([np.cos(az), np.sin(az), 0.0])
        R = _rodrigues(axis * tilt) @ _rodrigues(np.array([0.0, 0.0, spin]))
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = centre - R @ np.array([gw / 2, gh / 2, 0.0])
        pts = np.array([[-0.012, -0.012, 0], [gw + 0.012, -0.012, 0], [-0.012, gh + 0.012, 0],
                        [gw + 0.012, gh + 0.012, 0]])
        allp = np.concatenate([board.corner_points(), pts])
        q, okq = camera.project_valid(poses.transform(T, allp), check_image=False)
        if not np.all(okq):
            continue
        if q[:, 0].min() < 20 or q[:, 1].min() < 20 or q[:, 0].max() > camera.width - 21 or \
                q[:, 1].max() > camera.height - 21:
            continue
        out.append(T)
    return out


def _rodrigues(r: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(r, float).reshape(3, 1))[0]
