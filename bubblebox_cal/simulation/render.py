"""Physically based rendering of a calibration board through any `Camera` (lens model + optional housing).

For every pixel, `supersample` x `supersample` sub-pixel rays are back-projected through the camera and its
housing (`Camera.backproject_valid`: exact, vectorized, in chunks of rows to bound memory), intersected with
the board plane and the board's pattern is sampled there (trilinear mip-mapping of a `Board.image` texture whose
square edges lie on texel edges, see texture.py). Rays that miss the board see the background: the back-lit
white plates of the Bubble Box corridor in water, a grey lab in air. Then the image-formation effects are
applied in this order: lens defocus (Gaussian), motion blur (linear kernel), vignetting, sensor shot and read
noise, 8-bit quantization, optional JPEG compression.

Ground truth is independent of the image: corners are forward-projected with `Camera.project_valid` (for a
refractive camera that is the housing's exact `solve_in`).

Frames: `camera_from_board` maps board-frame points (targets.py conventions, metres) to the camera frame
(OpenCV axes). Pixels: OpenCV convention, centre of the top-left pixel = (0, 0).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from bubblebox_cal.calibration.targets import Board
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.simulation import optics, texture
from bubblebox_core.errors import InputError

CHUNK_SAMPLES = 1 << 20  # rays per chunk (~100 MB of temporaries at float64)


@dataclasses.dataclass(frozen=True)
class Lighting:
    """Radiometry as a fraction of the sensor's full scale (1.0 = 255 in an 8-bit image).

    `background`: radiance of what is behind the board (the back-lit plate in water, the lab in air).
    `background_unevenness`: relative drop of the background from the image centre to the image corner
    (uneven back-lighting), `background_gradient`: relative left-to-right change of it.
    `vignetting`: relative drop of everything at the image corner (cos^4-like radial falloff).
    `board_white`, `board_black`: radiance of the lit print; `board_back`: the back of the plate.
    """
    background: float = 0.92
    background_unevenness: float = 0.0
    background_gradient: float = 0.0
    vignetting: float = 0.0
    board_white: float = 0.85
    board_black: float = 0.06
    board_back: float = 0.35

    @classmethod
    def water(cls, realistic: bool = True) -> "Lighting":
        """Back-lit white plates behind the board; `realistic` adds uneven light and vignetting."""
        if realistic:
            return cls(background=0.92, background_unevenness=0.25, background_gradient=0.08, vignetting=0.2)
        return cls(background=0.92)

    @classmethod
    def air(cls, realistic: bool = True) -> "Lighting":
        """A grey lab behind the board."""
        if realistic:
            return cls(background=0.45, background_unevenness=0.15, background_gradient=0.1, vignetting=0.2)
        return cls(background=0.45)


@dataclasses.dataclass
class CameraRays:
    """Sub-pixel rays of one camera, reusable for every frame, camera frame, float32, component-major:
    `dirs` and `origins` have shape (3, H*s, W*s); `valid` (H*s, W*s); `valid_fraction` (H, W) per pixel.

    `origins` is None for a camera without a housing (all rays start at the projection centre).
    """
    supersample: int
    width: int
    height: int
    origins: np.ndarray | None
    dirs: np.ndarray
    valid: np.ndarray
    valid_fraction: np.ndarray

    @property
    def count(self) -> int:
        return int(self.valid.size)

    @property
    def nbytes(self) -> int:
        return self.dirs.nbytes + self.valid.nbytes + (0 if self.origins is None else self.origins.nbytes)


@dataclasses.dataclass(frozen=True)
class PlateBackdrop:
    """What a camera sees behind the board: back-lit plates (rig_file.Plate, given in the rig frame) and, for
    rays that miss them, a uniform `surround` radiance. `camera_from_rig` places it in one camera's frame.

    Plates are opaque: a board (or corner) farther along the ray than a plate is hidden by it.
    """
    plates: tuple
    camera_from_rig: np.ndarray
    surround: float = 0.12

    def evaluate(self, o: np.ndarray | None, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays (camera frame, component-major (3, ...); o None = all from the origin) -> (radiance, distance
        to the nearest plate or inf), each of shape d.shape[1:]."""
        shape = d.shape[1:]
        rad = np.full(shape, self.surround, np.float32)
        best = np.full(shape, np.inf, np.float32)
        R = self.camera_from_rig[:3, :3]
        t = self.camera_from_rig[:3, 3]
        for p in self.plates:
            c = (R @ p.centre + t).astype(np.float32)
            n = (R @ p.normal).astype(np.float32)
            u = (R @ p.u_axis).astype(np.float32)
            v = (R @ p.v_axis).astype(np.float32)
            dn = _dot(d, n)
            with np.errstate(divide="ignore", invalid="ignore"):
                if o is None:  # q = lam d - c
                    lam = (c @ n) / dn
                    a = (lam * _dot(d, u) - c @ u) / np.float32(p.half_u)
                    b = (lam * _dot(d, v) - c @ v) / np.float32(p.half_v)
                else:
                    lam = (c @ n - _dot(o, n)) / dn
                    a = (_dot(o, u) + lam * _dot(d, u) - c @ u) / np.float32(p.half_u)
                    b = (_dot(o, v) + lam * _dot(d, v) - c @ v) / np.float32(p.half_v)
            hit = (lam > 0) & (np.abs(a) <= 1) & (np.abs(b) <= 1) & (lam < best)
            level = p.level * (1.0 - p.unevenness * (a * a + b * b) / 2) * (1.0 + p.gradient * a / 2)
            rad = np.where(hit, level, rad).astype(np.float32)
            best = np.where(hit, lam, best).astype(np.float32)
        return rad, best


def _dot(a: np.ndarray, v) -> np.ndarray:
    """Component-major (3, ...) array dotted with a 3-vector."""
    return a[0] * np.float32(v[0]) + a[1] * np.float32(v[1]) + a[2] * np.float32(v[2])


def subpixel_grid(camera: Camera, supersample: int, row0: int, row1: int) -> np.ndarray:
    """Sub-pixel sample positions of image rows [row0, row1): ((row1-row0)*s, W*s, 2) pixels (u, v)."""
    s = int(supersample)
    u = (np.arange(camera.width * s) + 0.5) / s - 0.5
    v = (np.arange(row0 * s, row1 * s) + 0.5) / s - 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def _rays_for_rows(camera: Camera, s: int, row0: int, row1: int):
    px = subpixel_grid(camera, s, row0, row1)
    shape = px.shape[:2]
    o, d, valid = camera.backproject_valid(px.reshape(-1, 2))
    return o.reshape(*shape, 3), d.reshape(*shape, 3), valid.reshape(shape)


def _rows_per_chunk(camera: Camera, s: int) -> int:
    return max(1, CHUNK_SAMPLES // (camera.width * s * s))


def camera_rays(camera: Camera, supersample: int = 4) -> CameraRays:
    """Back-project every sub-pixel of `camera` once (float32 storage: 12-24 bytes per ray).

    Pass the result as `rays=` to `render_board_view` to render many frames of one camera without
    back-projecting again (the rays do not depend on the board pose).
    """
    s = int(supersample)
    H, W = camera.height, camera.width
    dirs = np.empty((3, H * s, W * s), np.float32)
    valid = np.empty((H * s, W * s), bool)
    origins = None if camera.housing is None else np.empty((3, H * s, W * s), np.float32)
    step = _rows_per_chunk(camera, s)
    for r0 in range(0, H, step):
        r1 = min(H, r0 + step)
        o, d, ok = _rays_for_rows(camera, s, r0, r1)
        dirs[:, r0 * s:r1 * s] = np.moveaxis(d, -1, 0)
        valid[r0 * s:r1 * s] = ok
        if origins is not None:
            origins[:, r0 * s:r1 * s] = np.moveaxis(o, -1, 0)
    return CameraRays(s, W, H, origins, dirs, valid, _box_down(valid.astype(np.float32), s))


def _finest_sampling(camera: Camera, camera_from_board: np.ndarray, board: Board, s: int) -> float:
    """Upper bound of sub-pixel samples per board square (pinhole estimate x 1.5 for refraction, distortion)."""
    x0, x1, y0, y1 = texture.board_extent(board)
    gx, gy = np.meshgrid(np.linspace(x0, x1, 9), np.linspace(y0, y1, 9))
    pts = poses.transform(camera_from_board, np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1))
    z = pts[:, 2]
    z = z[z > 1e-4]
    if z.size == 0:
        return texture.MIN_TEXELS_PER_SQUARE
    f = float(np.max(camera.lens.intrinsics()[:2]))
    return 1.5 * f * board.square_size / float(np.min(z)) * s


@dataclasses.dataclass(frozen=True)
class Defocus:
    """Thin-lens depth of field: entrance-pupil diameter `aperture_m` and focus distance `focus_m` (m, along
    the ray in the outer medium). The blur-circle diameter b (px) is `optics.blur_circle_px` at the distance of
    what each pixel sees; rendered as a Gaussian of sigma b / 4 (a disc's standard deviation), interpolated
    between a few blur levels per pixel (`optics.blur_per_pixel`)."""
    aperture_m: float
    focus_m: float

    def sigma_px(self, camera: Camera, distance: np.ndarray) -> np.ndarray:
        """Gaussian sigma (px) per pixel for the distances `distance` (m); 0 where the distance is 0."""
        b = optics.blur_circle_px(optics.focal_px(camera.lens), self.aperture_m, self.focus_m, distance)
        return np.nan_to_num(b / 4.0, nan=0.0, posinf=0.0)


def render_radiance(camera: Camera, camera_from_board, board: Board | None, *, supersample: int = 4,
                    rays: CameraRays | None = None, lighting: Lighting | None = None,
                    backdrop: PlateBackdrop | None = None,
                    defocus: Defocus | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free radiance image (H, W) float32 in full-scale units, and the board coverage (H, W) in [0, 1].

    Coverage is the fraction of each pixel's sub-pixel rays that hit the board (front or back). `board` None
    renders the background only. Behind the board: `backdrop` (ray-traced plates) if given, else the
    image-space background of `lighting` (default `Lighting()`: uniform back-light); vignetting from `lighting`.
    `defocus`: depth-dependent blur from the distance of what each pixel sees (board, plate; the lab at 2 m).
    """
    T = poses.check_pose(camera_from_board, "camera_from_board")
    lighting = lighting or Lighting()
    s = int(supersample)
    if s < 1:
        raise InputError(f"supersample must be >= 1, got {supersample}")
    if rays is not None and (rays.supersample != s or rays.width != camera.width or rays.height != camera.height):
        raise InputError("rays were computed for another camera size or supersample factor")
    H, W = camera.height, camera.width
    board_from_camera = poses.invert(T)
    R = board_from_camera[:3, :3].astype(np.float32)
    t = board_from_camera[:3, 3]
    x0, x1, y0, y1 = texture.board_extent(board) if board else (0.0, -1.0, 0.0, -1.0)
    k0 = texture.texels_per_square_for(board, _finest_sampling(camera, T, board, s)) if board else 0
    white, black = lighting.board_white, lighting.board_black
    hit_sum = np.zeros((H, W), np.float32)
    coverage = np.zeros((H, W), np.float32)
    depth_sum = np.zeros((H, W), np.float32) if defocus is not None else None
    c = s // 2
    if rays is not None:
        # background everywhere from the cached rays (one per pixel); the board only inside its bounding box
        bg_frac = rays.valid_fraction.copy()  # fraction of valid rays that see the background
        if backdrop is not None:
            bg_img, lam_img = backdrop.evaluate(None if rays.origins is None else rays.origins[:, c::s, c::s],
                                                rays.dirs[:, c::s, c::s])
        else:
            bg_img, lam_img = background_image(camera, lighting), None
        rlo, rhi, clo, chi = _board_bbox(camera, T, board) if board else (0, 0, 0, 0)
    else:
        bg_frac = np.zeros((H, W), np.float32)
        bg_img = background_image(camera, lighting) if backdrop is None else np.zeros((H, W), np.float32)
        lam_img = None if backdrop is None else np.full((H, W), np.inf, np.float32)
        rlo, rhi, clo, chi = 0, H, 0, W
    step = max(1, CHUNK_SAMPLES // (max(chi - clo, 1) * s * s))
    for r0 in range(rlo, rhi, step):
        r1 = min(rhi, r0 + step)
        lam_plate = None
        if rays is None:
            o, d, ok = _rays_for_rows(camera, s, r0, r1)
            d = np.ascontiguousarray(np.moveaxis(d, -1, 0), np.float32)
            o = None if camera.housing is None else np.ascontiguousarray(np.moveaxis(o, -1, 0), np.float32)
            if backdrop is not None:
                bg_img[r0:r1], lam_plate = backdrop.evaluate(None if o is None else o[:, c::s, c::s],
                                                             d[:, c::s, c::s])
                lam_img[r0:r1] = lam_plate
        else:
            rs, cs = slice(r0 * s, r1 * s), slice(clo * s, chi * s)
            d = rays.dirs[:, rs, cs]
            ok = rays.valid[rs, cs]
            o = None if rays.origins is None else rays.origins[:, rs, cs]
            lam_plate = None if lam_img is None else lam_img[r0:r1, clo:chi]
        # rays in the board frame; the board is the plane z = 0 (d is a unit vector: lam is a distance)
        dbz = _dot(d, R[2])
        if o is None:
            obx, oby, obz = (np.float32(v) for v in t)
        else:
            obx, oby, obz = (_dot(o, R[k]) + np.float32(t[k]) for k in range(3))
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = -obz / dbz
            X = obx + lam * _dot(d, R[0])
            Y = oby + lam * _dot(d, R[1])
        hit = ok & (lam > 0) & (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
        if backdrop is not None and lam_plate is not None and np.isfinite(lam_plate).any():
            hit &= lam < np.repeat(np.repeat(lam_plate, s, axis=0), s, axis=1)  # plates hide what is behind
        front = hit & (dbz > 0)
        if np.any(front):
            tex = _sample_pattern(board, k0, X, Y, s)
            value = black + (white - black) * tex
            value[~front] = 0.0
        else:
            value = np.zeros(X.shape, np.float32)
        value[hit & ~front] = lighting.board_back
        cols = slice(clo, chi) if rays is not None else slice(0, W)
        hit_sum[r0:r1, cols] = _box_down(value, s)
        if depth_sum is not None:
            depth_sum[r0:r1, cols] = _box_down(np.where(hit, lam, 0.0).astype(np.float32), s)
        coverage[r0:r1, cols] = _box_down(hit.astype(np.float32), s)
        bg_frac[r0:r1, cols] = _box_down((ok & ~hit).astype(np.float32), s)
    radiance = hit_sum + bg_frac * bg_img
    if defocus is not None:
        bg_depth = np.full((H, W), 2.0, np.float32) if lam_img is None else np.where(
            np.isfinite(lam_img), lam_img, 2.0).astype(np.float32)
        depth = depth_sum + (1.0 - coverage) * bg_depth  # coverage-weighted distance of what the pixel sees
        radiance = optics.blur_per_pixel(radiance, defocus.sigma_px(camera, depth))
    radiance *= vignetting_image(camera, lighting)
    return radiance.astype(np.float32), coverage


def _board_bbox(camera: Camera, camera_from_board: np.ndarray, board: Board) -> tuple[int, int, int, int]:
    """Pixel rows [r0, r1) and columns [c0, c1) that can see the board plate: the bounding box of the forward
    projection of its outline (64 points per edge, 3 px margin). The whole image when some outline point has
    no projection (the board crosses behind the camera or out of the housing's reach)."""
    H, W = camera.height, camera.width
    x0, x1, y0, y1 = texture.board_extent(board)
    t = np.linspace(0.0, 1.0, 64)
    xs = np.concatenate([x0 + (x1 - x0) * t, np.full(64, x1), x1 - (x1 - x0) * t, np.full(64, x0)])
    ys = np.concatenate([np.full(64, y0), y0 + (y1 - y0) * t, np.full(64, y1), y1 - (y1 - y0) * t])
    P = poses.transform(camera_from_board, np.stack([xs, ys, np.zeros_like(xs)], axis=1))
    px, ok = camera.project_valid(P, check_image=False)
    if not np.all(ok):
        return 0, H, 0, W
    m = 3
    c0 = int(np.clip(np.floor(px[:, 0].min()) - m, 0, W))
    c1 = int(np.clip(np.ceil(px[:, 0].max()) + m + 1, 0, W))
    r0 = int(np.clip(np.floor(px[:, 1].min()) - m, 0, H))
    r1 = int(np.clip(np.ceil(px[:, 1].max()) + m + 1, 0, H))
    if c1 <= c0 or r1 <= r0:
        return 0, 0, 0, 0
    return r0, r1, c0, c1


def _box_down(a: np.ndarray, s: int) -> np.ndarray:
    """Mean over s x s blocks (exact box filter for an integer factor)."""
    import cv2

    if s == 1:
        return a
    return cv2.resize(a, (a.shape[1] // s, a.shape[0] // s), interpolation=cv2.INTER_AREA)


def _sample_pattern(board: Board, k0: int, X: np.ndarray, Y: np.ndarray, s: int) -> np.ndarray:
    """Texture values at the sub-pixel board coordinates X, Y (m); mip level chosen per pixel from the
    spacing of neighbouring pixels' board points divided by s (the sub-pixel sample spacing)."""
    c = s // 2
    Xp, Yp = X[c::s, c::s], Y[c::s, c::s]
    foot = np.zeros(Xp.shape, np.float32)
    if Xp.shape[1] > 1:
        du = np.hypot(np.diff(Xp, axis=1), np.diff(Yp, axis=1))
        foot = np.maximum(foot, np.concatenate([du, du[:, -1:]], axis=1))
    if Xp.shape[0] > 1:
        dv = np.hypot(np.diff(Xp, axis=0), np.diff(Yp, axis=0))
        foot = np.maximum(foot, np.concatenate([dv, dv[-1:]], axis=0))
    return texture.sample_trilinear(board, k0, X, Y, foot / s, block=s)


def _radius2(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    H, W = camera.height, camera.width
    u = (np.arange(W) - (W - 1) / 2) / ((W - 1) / 2 if W > 1 else 1)
    v = (np.arange(H) - (H - 1) / 2) / ((H - 1) / 2 if H > 1 else 1)
    uu, vv = np.meshgrid(u, v)
    return (uu**2 + vv**2) / 2.0, uu  # r2 = 1 at the image corner; uu in [-1, 1]


def background_image(camera: Camera, lighting: Lighting) -> np.ndarray:
    """Radiance of the background (H, W): the plate's level with a radial falloff and a gradient."""
    r2, uu = _radius2(camera)
    bg = lighting.background * (1.0 - lighting.background_unevenness * r2) * (1.0 + 0.5 * lighting.background_gradient * uu)
    return bg.astype(np.float32)


def vignetting_image(camera: Camera, lighting: Lighting) -> np.ndarray:
    """Multiplicative vignetting (H, W): 1 at the centre, 1 - vignetting at the corners."""
    r2, _ = _radius2(camera)
    return (1.0 - lighting.vignetting * r2).astype(np.float32)


def corner_ground_truth(camera: Camera, camera_from_board, board: Board,
                        backdrop: PlateBackdrop | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Exact corner pixels (n, 2) by forward projection and visibility (n,), in corner-id order.

    Visible = the projection exists and lies inside the image, the printed side faces the camera (the
    projection centre is on the -z side of the board), and no plate of `backdrop` lies between the housing
    and the corner (the board is planar, so it never hides its own printed side). Invisible corners keep their
    pixel where the projection exists (it may be outside the image); NaN where it does not.
    """
    T = poses.check_pose(camera_from_board, "camera_from_board")
    pts = poses.transform(T, board.corner_points())
    px, ok = camera.project_valid(pts, check_image=False)
    inside = ok & camera.lens.in_image(px)
    centre_board = poses.invert(T)[:3, 3]
    visible = inside & bool(centre_board[2] < 0)
    if backdrop is not None and backdrop.plates and visible.any():
        o, d, okb = camera.backproject_valid(px[visible])
        dist = np.linalg.norm(pts[visible] - o, axis=1)
        _, lam_plate = backdrop.evaluate(o.T.astype(np.float32), d.T.astype(np.float32))
        idx = np.flatnonzero(visible)
        visible[idx[~(okb & (dist < lam_plate))]] = False
    return px, visible


def apply_sensor(radiance: np.ndarray, *, blur_sigma_px: float = 0.0, motion_blur_px: float = 0.0,
                 motion_blur_angle_rad: float = 0.0, noise_sigma: float = 0.0, full_well_electrons: float | None = None,
                 jpeg_quality: int | None = None, rng: np.random.Generator | None = None) -> np.ndarray:
    """Radiance (H, W) in full-scale units -> uint8 image.

    `blur_sigma_px`: Gaussian defocus (px). `motion_blur_px`: length of a linear motion-blur kernel (px) at
    `motion_blur_angle_rad` from the +u axis. `full_well_electrons`: Poisson shot noise for a sensor with that
    full-well capacity (None = off). `noise_sigma`: Gaussian read noise, in 8-bit digital numbers.
    `jpeg_quality`: 1..100 to pass the image through JPEG (lossy) compression.
    """
    import cv2

    img = np.asarray(radiance, np.float32)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px, borderType=cv2.BORDER_REFLECT)
    if motion_blur_px > 0:
        img = cv2.filter2D(img, -1, optics.line_kernel(motion_blur_px, motion_blur_angle_rad),
                           borderType=cv2.BORDER_REFLECT)
    needs_rng = noise_sigma > 0 or full_well_electrons
    if needs_rng and rng is None:
        rng = np.random.default_rng()
    if full_well_electrons:
        e = np.clip(img, 0, None) * float(full_well_electrons)
        img = (rng.poisson(e) / float(full_well_electrons)).astype(np.float32)
    dn = img * 255.0
    if noise_sigma > 0:
        dn = dn + rng.normal(0.0, noise_sigma, dn.shape).astype(np.float32)
    out = np.clip(np.rint(dn), 0, 255).astype(np.uint8)
    if jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return out


def render_board_view(camera: Camera, camera_from_board, board: Board, *, supersample: int = 4,
                      noise_sigma: float = 0.0, blur_sigma_px: float = 0.0, rng: np.random.Generator | None = None,
                      lighting: Lighting | None = None, rays: CameraRays | None = None,
                      motion_blur_px: float = 0.0, motion_blur_angle_rad: float = 0.0,
                      full_well_electrons: float | None = None, jpeg_quality: int | None = None,
                      backdrop: PlateBackdrop | None = None, defocus: Defocus | None = None):
    """Render one view of `board` and its exact ground truth.

    camera: any `Camera` (in air without a housing, or with a flat/dome port; rays leave the housing into
        its outer medium). camera_from_board: 4x4 pose (m). supersample: s x s rays per pixel.
    noise_sigma: Gaussian read noise in 8-bit digital numbers. blur_sigma_px: Gaussian defocus (px).
    rng: numpy Generator for the noise (default: fresh entropy). lighting: `Lighting` (default: uniform
        white back-light, no vignetting). rays: `camera_rays(camera, supersample)` to reuse across frames.
    Returns (image uint8 (H, W), corners_px (n, 2) float64, visible (n,) bool), corners in board id order
    (targets.Board.corner_points); see `corner_ground_truth` for what visible means.
    """
    radiance, _ = render_radiance(camera, camera_from_board, board, supersample=supersample, rays=rays,
                                  lighting=lighting, backdrop=backdrop, defocus=defocus)
    image = apply_sensor(radiance, blur_sigma_px=blur_sigma_px, motion_blur_px=motion_blur_px,
                         motion_blur_angle_rad=motion_blur_angle_rad, noise_sigma=noise_sigma,
                         full_well_electrons=full_well_electrons, jpeg_quality=jpeg_quality, rng=rng)
    corners, visible = corner_ground_truth(camera, camera_from_board, board, backdrop)
    return image, corners, visible
