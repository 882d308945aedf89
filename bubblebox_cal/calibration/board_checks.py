"""Checks of a found checkerboard grid before it is used: is it the board, the whole board and nothing else?

A detector that "finds" a grid can be wrong in ways its own tests pass: a row or column on the paper's white
border against a dark backing, the grid turned 90° (border rows standing in for the missing ones), a grid
shifted by a square, a spec smaller than the printed board. Every check here looks at the image, not at the
detector's confidence:

- `geometry`: each corner against the homography of its neighbours (leave-one-out, the 5 x 5 corners around
  it: robust to lens distortion), in squares;
- `contrast`: every square between the corners, sampled in its middle, differs from its neighbours in the
  checker's sense by at least `min_square_contrast` of the board's black-to-white range;
- `border`: the squares just outside the grid (between the outermost corners and the paper) must alternate
  like a checker on every side that is in the image; a side where they do not is the paper's edge: the grid
  includes the border;
- `beyond`: the squares two steps outside must not alternate (else the printed board has more squares than
  the spec: its corner ids would be ambiguous);
- `turned` (over a session, `turned_views`): a view whose board axes are turned from the consensus of the
  other views by more than `max_turn_deg`.

Pixels: OpenCV convention; `px` in corner-id order (row-major over inner corners).
"""
from __future__ import annotations

import numpy as np

# the middle of a square: sample points at these fractions of its sides (3 x 3 of them)
_SAMPLE_FRACS = np.array([0.3, 0.5, 0.7])


def _bilinear_cells(p00, p01, p10, p11):
    """Sample points (..., 9, 2) inside the quads given by their 4 corners (..., 2) each."""
    a, b = np.meshgrid(_SAMPLE_FRACS, _SAMPLE_FRACS)
    a, b = a.reshape(-1, 1), b.reshape(-1, 1)
    top = p00[..., None, :] * (1 - a) + p01[..., None, :] * a
    bot = p10[..., None, :] * (1 - a) + p11[..., None, :] * a
    return top * (1 - b) + bot * b


def _sample(gray, pts):
    """Median grey level over the sample points of each cell; NaN for a cell with a point off the image."""
    import cv2

    h, w = gray.shape
    flat = pts.reshape(-1, 2).astype(np.float32)
    inside = (flat[:, 0] >= 0) & (flat[:, 0] <= w - 1) & (flat[:, 1] >= 0) & (flat[:, 1] <= h - 1)
    vals = cv2.remap(gray, flat[:, 0].reshape(1, -1), flat[:, 1].reshape(1, -1), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).reshape(-1).astype(np.float64)
    vals[~inside] = np.nan
    vals = vals.reshape(pts.shape[:-1])
    out = np.median(vals, axis=-1)
    out[np.isnan(vals).any(axis=-1)] = np.nan
    return out


def _extend(g, steps: int):
    """The corner grid (ny, nx, 2) extended by `steps` rows/columns on every side by linear extrapolation of
    the last corner spacing (a square or two beyond the inner corners: perspective changes it little)."""
    for _ in range(steps):
        top = 2 * g[0] - g[1]
        bot = 2 * g[-1] - g[-2]
        g = np.concatenate([top[None], g, bot[None]], axis=0)
        left = 2 * g[:, 0] - g[:, 1]
        right = 2 * g[:, -1] - g[:, -2]
        g = np.concatenate([left[:, None], g, right[:, None]], axis=1)
    return g


def _cell_values(gray, g):
    """Values of the cells between the corners of grid g (ny, nx, 2) -> (ny - 1, nx - 1)."""
    pts = _bilinear_cells(g[:-1, :-1], g[:-1, 1:], g[1:, :-1], g[1:, 1:])
    return _sample(gray, pts)


def geometry_residuals(board, px: np.ndarray, predictions: bool = False):
    """Per corner (id order): distance from the homography of its neighbours (the corners at most 2 rows and 2
    columns away, itself left out), in squares (the local square size from that homography). With
    `predictions`, also the predicted pixels (N, 2)."""
    nx, ny = board.inner_x, board.inner_y
    obj = board.corner_points()[:, :2] / board.square_size
    r, c = np.divmod(np.arange(nx * ny), nx)
    out = np.zeros(nx * ny)
    pred = np.array(px, float, copy=True)
    for i in range(nx * ny):
        nb = np.flatnonzero((np.abs(r - r[i]) <= 2) & (np.abs(c - c[i]) <= 2))
        nb = nb[nb != i]
        if nb.size < 6:
            continue
        q, sq = _homography_prediction(obj[nb], px[nb], obj[i])
        if q is None:
            out[i] = np.inf
            continue
        out[i] = np.linalg.norm(q - px[i]) / max(sq, 1e-9)
        pred[i] = q
    return (out, pred) if predictions else out


def _homography_prediction(obj_nb, px_nb, obj_i):
    """The pixel of board point `obj_i` (in squares) predicted by the homography of its neighbours
    (`obj_nb` -> `px_nb`), and the local square size there (px); (None, None) when no homography fits."""
    import cv2

    H, _ = cv2.findHomography(obj_nb, px_nb, 0)
    if H is None:
        return None, None
    q = cv2.perspectiveTransform(np.array([obj_i, obj_i + [1, 0], obj_i + [0, 1]]).reshape(-1, 1, 2),
                                 H).reshape(-1, 2)
    return q[0], min(np.linalg.norm(q[1] - q[0]), np.linalg.norm(q[2] - q[0]))


_SIDES = ("top", "bottom", "left", "right")


def _side_alternation(vals, sgn, side):
    """Alternation of a ring of cells on one side: mean of sign * (value - mean), over the cells in the image."""
    line = {"top": (vals[0, 1:-1], sgn[0, 1:-1]), "bottom": (vals[-1, 1:-1], sgn[-1, 1:-1]),
            "left": (vals[1:-1, 0], sgn[1:-1, 0]), "right": (vals[1:-1, -1], sgn[1:-1, -1])}[side]
    v, s = line
    ok = np.isfinite(v)
    if ok.sum() < 3:
        return None
    v, s = v[ok], s[ok]
    return float(np.mean(s * (v - v.mean())))


def check_checkerboard(gray: np.ndarray, board, px: np.ndarray, settings) -> tuple[str | None, str | None, dict]:
    """(reason code or None, reason or None, metrics) for a full checkerboard grid `px` (id order).

    Codes: "geometry", "contrast", "inverted", "border", "beyond". Metrics (for the detections file):
    max_residual_sq, min_square_contrast (fraction of the board's range), ring alternation per side.
    """
    nx, ny = board.inner_x, board.inner_y
    g = np.asarray(px, float).reshape(ny, nx, 2)
    res = geometry_residuals(board, px)
    metrics = {"max_residual_sq": round(float(res.max()), 4)}
    worst = int(np.argmax(res))
    if res[worst] > settings.max_residual_sq:
        return ("geometry", f"corner {worst} is {res[worst]:.2f} squares off the homography of its neighbours "
                f"(> {settings.max_residual_sq:g}): the grid is not a regular checkerboard (a row or column "
                "on the border or on something else)", metrics)
    e2 = _extend(g, 2)
    vals = _cell_values(gray, e2)  # (ny + 3, nx + 3): two rings around the (ny - 1) x (nx - 1) inner cells
    # square (row, col) of the board for cell (i, j) of e2: (i - 1, j - 1); square (0, 0) is black
    ii, jj = np.meshgrid(np.arange(ny + 3) - 1, np.arange(nx + 3) - 1, indexing="ij")
    sgn = np.where((ii + jj) % 2 == 0, -1.0, 1.0)  # +1 where white is expected
    inner = vals[2:-2, 2:-2]
    isg = sgn[2:-2, 2:-2]
    if not np.all(np.isfinite(inner)):
        return "geometry", "squares of the grid lie outside the image", metrics
    white = np.median(inner[isg > 0])
    black = np.median(inner[isg < 0])
    span = white - black
    if span <= 0:
        return ("inverted", "the squares between the corners are white where the board has black ones: the grid "
                "is shifted by one square (or the board is not the spec's)", metrics)
    # each square against the mean of its 4 neighbours (inside the grid's ring of squares) in the checker's sense
    v1 = vals[1:-1, 1:-1]
    s1 = sgn[1:-1, 1:-1]
    with np.errstate(invalid="ignore"):
        nbm = np.nanmean(np.stack([np.pad(v1, 1, constant_values=np.nan)[a:a + v1.shape[0], b:b + v1.shape[1]]
                                   for a, b in ((0, 1), (2, 1), (1, 0), (1, 2))]), axis=0)
    local = (s1 * (v1 - nbm) / span)[1:-1, 1:-1]  # the inner squares, against all their neighbours
    metrics["min_square_contrast"] = round(float(np.nanmin(local)), 4)
    if np.nanmin(local) < settings.min_square_contrast:
        r, c = np.unravel_index(int(np.nanargmin(local)), local.shape)
        return ("contrast", f"square (row {r + 1}, column {c + 1}) has contrast {np.nanmin(local):.2f} of the board's "
                f"range against its neighbours (< {settings.min_square_contrast:g}): not a checker square "
                "(glare, a reflection, or the grid is not on the board)", metrics)
    ring1, ring2 = {}, {}
    for side in _SIDES:
        a1 = _side_alternation(vals[1:-1, 1:-1], sgn[1:-1, 1:-1], side)
        a2 = _side_alternation(vals, sgn, side)
        ring1[side] = None if a1 is None else round(a1 / span, 3)
        ring2[side] = None if a2 is None else round(a2 / span, 3)
    metrics["ring_alternation"] = ring1
    metrics["beyond_alternation"] = ring2
    need = settings.min_square_contrast / 2  # a ring's alternation is half a square's contrast
    flat = [s for s in _SIDES if ring1[s] is not None and ring1[s] < need]
    if flat:
        return ("border", f"no checker squares beyond the grid's {' and '.join(flat)} side(s) (alternation "
                f"{', '.join(f'{ring1[s]:.2f}' for s in flat)} < {need:g}): that row/column of corners lies on the "
                "board's border (paper margin against the backing), or the grid is turned", metrics)
    more = [s for s in _SIDES if ring2[s] is not None and ring2[s] > 2 * need]
    if more:
        return ("beyond", f"the checker pattern continues beyond the grid's {' and '.join(more)} side(s): the printed "
                f"board has more squares than the spec {board.spec}; count its inner corners", metrics)
    return None, None, metrics


def board_axis_angles(board, px: np.ndarray) -> np.ndarray | float:
    """In-image angle (rad, modulo pi) of the board's x axis: from the mean of the rows' first corners to the
    mean of their last corners."""
    g = np.asarray(px, float).reshape(board.inner_y, board.inner_x, 2)
    d = g[:, -1].mean(axis=0) - g[:, 0].mean(axis=0)
    return float(np.arctan2(d[1], d[0]) % np.pi)


def turned_views(angles: dict, max_turn_deg: float, min_views: int = 5, consensus: float = 0.8) -> dict:
    """{frame: turn (deg)} of the views whose board x axis is turned more than `max_turn_deg` from the consensus
    of the views (angles modulo 180°, circular mean of doubled angles); none when fewer than `min_views` views
    or when fewer than `consensus` of them agree within `max_turn_deg / 2` (a session that turns the board
    on purpose)."""
    if len(angles) < min_views or max_turn_deg >= 90:
        return {}
    keys = list(angles)
    a = np.array([angles[k] for k in keys])
    z = np.exp(2j * a)
    mean = np.angle(np.median(z.real) + 1j * np.median(z.imag)) / 2
    dev = np.degrees(np.abs((a - mean + np.pi / 2) % np.pi - np.pi / 2))
    if np.mean(dev <= max_turn_deg / 2) < consensus:
        return {}
    return {k: float(d) for k, d in zip(keys, dev) if d > max_turn_deg}


# --------------------------------------------------------------------------------------------- ChArUco
# The same per-detection checks for ChArUco detections, where they apply: `geometry` (each detected corner
# against the homography of the detected corners around it) and `contrast` (every solid square whose four
# corners were detected against the white margins of its marker squares). `border` and `beyond` do not apply:
# a ChArUco corner's id comes from the markers around it, not from counting rows, so a grid cannot slide onto
# the paper's border. Neither does `turned`: the markers fix the board's orientation, so a view turned from
# the others is a board that really was turned (ChArUco views are partial and spun on purpose), never a grid
# of border rows; its in-image angle is recorded (`axis_angle_deg`) but not rejected.

def charuco_geometry_residuals(board, ids: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Per detected corner: distance (squares) from the homography of the other detected corners around it
    (leave-one-out): the 8 nearest (1 row and column away) when at least 6 of them are detected, else those at
    most 2 rows and columns away; NaN where fewer than 6. With all 8 nearest, or 10 of the farther ones,
    detected the prediction is a quadratic fit of them (it follows lens distortion: through the gopro-tank preset's wide-angle lens a
    homography of the 8 true corners around a true corner misses it by 0.10 squares, the 5 x 5 patch of
    `geometry_residuals` by 0.18)."""
    ids = np.asarray(ids, int)
    obj = board.corner_points()[ids, :2] / board.square_size
    r, c = np.divmod(ids, board.inner_x)
    out = np.full(len(ids), np.nan)
    for i in range(len(ids)):
        for reach in (1, 2):
            nb = np.flatnonzero((np.abs(r - r[i]) <= reach) & (np.abs(c - c[i]) <= reach))
            nb = nb[nb != i]
            if nb.size >= 6 and len(np.unique(r[nb])) >= 2 and len(np.unique(c[nb])) >= 2:
                break
        else:
            continue
        pred, sq = _homography_prediction(obj[nb], px[nb], obj[i])
        if pred is None:
            out[i] = np.inf
            continue
        if (reach == 1 and nb.size == 8) or (reach == 2 and nb.size >= 10):
            d = obj[nb] - obj[i]
            A = np.column_stack([np.ones(nb.size), d[:, 0], d[:, 1], d[:, 0] ** 2, d[:, 0] * d[:, 1], d[:, 1] ** 2])
            pred = np.linalg.lstsq(A, px[nb], rcond=None)[0][0]  # the fit at the corner itself (d = 0)
        out[i] = np.linalg.norm(pred - px[i]) / max(sq, 1e-9)
    return out


def charuco_solid_squares(board, marker_centres: np.ndarray) -> np.ndarray:
    """(k, 2) (row, column) of the board's squares that carry no marker (the solid black ones), from the
    markers' centres in the board frame (m)."""
    s = board.square_size
    has = np.zeros((board.squares_y, board.squares_x), bool)
    mc = np.floor(np.asarray(marker_centres, float).reshape(-1, 2) / s).astype(int)
    has[np.clip(mc[:, 1], 0, board.squares_y - 1), np.clip(mc[:, 0], 0, board.squares_x - 1)] = True
    return np.argwhere(~has)


def check_charuco(gray: np.ndarray, board, ids: np.ndarray, px: np.ndarray, solid: np.ndarray,
                  settings) -> tuple[str | None, str | None, dict]:
    """(reason code or None, reason or None, metrics) for a ChArUco detection (ids ascending, px (n, 2)).

    `solid`: `charuco_solid_squares`. Codes: "geometry", "contrast". Metrics: max_residual_sq,
    min_square_contrast (fraction of the black-to-margin range), squares_checked, axis_angle_deg."""
    import cv2

    ids = np.asarray(ids, int)
    px = np.asarray(px, float)
    metrics: dict = {}
    res = charuco_geometry_residuals(board, ids, px)
    if np.isfinite(res).any() or np.isinf(res).any():
        worst = int(np.nanargmax(res))
        metrics["max_residual_sq"] = round(float(res[worst]), 4)
        if res[worst] > settings.max_residual_sq:
            return ("geometry", f"corner {int(ids[worst])} is {res[worst]:.2f} squares off the homography of the "
                    f"detected corners around it (> {settings.max_residual_sq:g}): a corner interpolated or "
                    "refined onto something else (glare, an occluder, a marker edge)", metrics)
    if len(ids) >= 4:
        H, _ = cv2.findHomography(board.corner_points()[ids, :2], px, 0)
        if H is not None:
            d = cv2.perspectiveTransform(np.array([[[0.0, 0.0]], [[board.square_size, 0.0]]]), H).reshape(2, 2)
            metrics["axis_angle_deg"] = round(float(np.degrees(np.arctan2(*(d[1] - d[0])[::-1]))), 2)
    # solid squares whose 4 corners are detected: square (r, c) has the inner corners (r-1..r, c-1..c)
    nx = board.inner_x
    where = {int(k): i for i, k in enumerate(ids)}
    quads, sides_ok = [], []
    for r, c in np.asarray(solid, int).reshape(-1, 2):
        if not (1 <= r <= board.squares_y - 2 and 1 <= c <= board.squares_x - 2):
            continue
        k = [(r - 1) * nx + (c - 1), (r - 1) * nx + c, r * nx + (c - 1), r * nx + c]
        if all(q in where for q in k):
            quads.append([px[where[q]] for q in k])  # p00, p01 (x + 1), p10 (y + 1), p11
            sides_ok.append((r, c))
    metrics["squares_checked"] = len(quads)
    if not quads:
        return None, None, metrics
    quads = np.asarray(quads)  # (k, 4, 2)
    margin = (board.square_size - board.marker_size) / (2 * board.square_size)  # white margin, squares
    unit = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], np.float32)
    f = np.array([0.3, 0.5, 0.7])
    a, b = np.meshgrid(f, f)
    inner_pts = np.stack([a.ravel(), b.ravel()], axis=1)
    o = -margin / 2  # just outside each side, in the middle of the neighbouring marker square's margin
    outer_pts = np.concatenate([np.stack([f, np.full(3, o)], 1), np.stack([f, np.full(3, 1 - o)], 1),
                                np.stack([np.full(3, o), f], 1), np.stack([np.full(3, 1 - o), f], 1)])
    black, white = [], []
    for q in quads:
        Hq = cv2.getPerspectiveTransform(unit, q.astype(np.float32))
        pts = cv2.perspectiveTransform(np.concatenate([inner_pts, outer_pts]).reshape(-1, 1, 2), Hq).reshape(-1, 2)
        v = _sample(gray, pts.reshape(-1, 1, 2))  # one value per point
        black.append(np.nanmedian(v[:9]) if np.isfinite(v[:9]).any() else np.nan)
        white.append(np.nanmedian(v[9:]) if np.isfinite(v[9:]).any() else np.nan)
    black, white = np.asarray(black), np.asarray(white)
    span = float(np.nanmedian(white) - np.nanmedian(black))
    if not np.isfinite(span) or span <= 0:
        return ("contrast", "the solid squares between the detected corners are not darker than the markers' white "
                "margins: the corners are not on this board's squares", metrics)
    local = (white - black) / span
    metrics["min_square_contrast"] = round(float(np.nanmin(local)), 4)
    if np.nanmin(local) < settings.min_square_contrast:
        r, c = sides_ok[int(np.nanargmin(local))]
        return ("contrast", f"square (row {r}, column {c}) has contrast {np.nanmin(local):.2f} of the board's range "
                f"against its markers' white margins (< {settings.min_square_contrast:g}): not a checker square "
                "(glare, a reflection, an occluder)", metrics)
    return None, None, metrics


def charuco_marker_prediction_errors(board, ids: np.ndarray, px: np.ndarray, marker_obj: dict,
                                     mcorners, mids) -> tuple[np.ndarray, np.ndarray]:
    """Per detected ChArUco corner: (distance in px from the position predicted by the detected corner quads
    of the markers that touch it, less the median such offset of its neighbours; rms px residual of that
    prediction's fit). The prediction is one homography
    (board frame to image) of the touching markers' 4 or 8 corners; its residual measures how well the marker
    corners themselves are located (it grows with blur on large squares and with lens distortion). The marker corners are found by the marker detector, independently of the corner refinement, so a
    refined corner that slid along the thin white gap between two markers shows up here even though it stays
    consistent with its neighbours. NaN where no touching marker was detected."""
    import cv2

    ids = np.asarray(ids, int)
    n = len(ids)
    err_px, fit_rms, off = np.full(n, np.nan), np.full(n, np.nan), np.full((n, 2), np.nan)
    if mids is None or n == 0:
        return err_px, fit_rms
    s = board.square_size
    quads = {int(i): np.asarray(c, float).reshape(4, 2) for i, c in zip(np.asarray(mids).reshape(-1), mcorners)
             if int(i) in marker_obj}
    if not quads:
        return err_px, fit_rms
    mid = np.array(list(quads))
    centres = np.array([marker_obj[i][:, :2].mean(axis=0) for i in mid])
    obj = board.corner_points()[ids, :2]
    for k in range(n):
        touch = mid[np.linalg.norm(centres - obj[k], axis=1) < 0.8 * s]  # the diagonal markers, 0.71 squares away
        if touch.size == 0:
            continue
        src = np.concatenate([marker_obj[i][:, :2] for i in touch])
        dst = np.concatenate([quads[i] for i in touch])
        H, _ = cv2.findHomography(src, dst, 0)
        if H is None:
            continue
        pred = cv2.perspectiveTransform(obj[k].reshape(1, 1, 2), H).reshape(2)
        fit = cv2.perspectiveTransform(src.reshape(-1, 1, 2), H).reshape(-1, 2)
        off[k] = px[k] - pred
        fit_rms[k] = float(np.sqrt(np.mean(np.sum((fit - dst) ** 2, axis=1))))
    # the markers' prediction is biased by lens distortion (and by blur on their L-shaped corners) the same way
    # for neighbouring corners: compare each corner's offset with the median offset of the corners within 1.5
    # squares (at least 2 of them), so only an offset of its own counts
    has = np.flatnonzero(np.isfinite(off[:, 0]))
    for k in has:
        nb = has[(np.linalg.norm(obj[has] - obj[k], axis=1) < 1.5 * s) & (has != k)]
        err_px[k] = float(np.linalg.norm(off[k] - (np.median(off[nb], axis=0) if nb.size >= 2 else 0.0)))
    return err_px, fit_rms
