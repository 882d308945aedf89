"""Calibration boards: checkerboard and ChArUco, from short spec strings, shared by detection and rendering.

Spec strings:
- `checkerboard:9x6:0.025` — inner corners, columns x rows (OpenCV patternSize), square size in metres.
- `charuco:10x7:0.030:0.022:DICT_5X5_100` — squares x squares, square and marker size in metres, dictionary.

Board frame (metres): OpenCV's `cv2.aruco.CharucoBoard` frame for both kinds — origin at the top-left outer
corner of the square grid, x along the columns, y along the rows (down the printed page), z = 0 on the
printed surface and +z into the board (right-handed). Corner ids are row-major over inner corners:
id = row * (inner columns) + column, inner corner (c, r) at ((c + 1) s, (r + 1) s, 0).

Board files (JSON or YAML) hold the fields of `Board.to_dict()` (`kind`, `squares_x`, `squares_y`,
`square_size`, and for ChArUco `marker_size`, `dictionary`) or just `{"spec": "..."}`; `load_target` accepts
a spec string or such a file. `print_board` writes a print-ready PDF/SVG (exact physical size) or PNG (given DPI).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from bubblebox_core.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text
from bubblebox_core.target_spec import TargetSpec, TargetSpecError, parse_target_spec, spec_fields


@dataclasses.dataclass(frozen=True)
class Board(TargetSpec):
    """A planar calibration board (the fields of `TargetSpec`: squares, metres) with its geometry and images."""

    @property
    def n_corners(self) -> int:
        return self.inner_x * self.inner_y

    @property
    def size_m(self) -> tuple[float, float]:
        """Width and height of the square grid, metres."""
        return self.squares_x * self.square_size, self.squares_y * self.square_size

    # -- geometry
    def corner_points(self) -> np.ndarray:
        """(n_corners, 3) inner-corner positions in the board frame (m), in id order."""
        c, r = np.meshgrid(np.arange(self.inner_x), np.arange(self.inner_y))
        pts = np.zeros((self.n_corners, 3))
        pts[:, 0] = (c.reshape(-1) + 1) * self.square_size
        pts[:, 1] = (r.reshape(-1) + 1) * self.square_size
        return pts

    def cv2_board(self):
        """The OpenCV `cv2.aruco.CharucoBoard` (ChArUco only, non-legacy layout)."""
        import cv2

        if self.kind != "charuco":
            raise TargetSpecError("cv2_board() is for ChArUco boards")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_size,
                                      self.marker_size, dictionary)

    def image(self, px_per_square: int = 100, margin_squares: float = 0.5) -> np.ndarray:
        """The board's pattern as a uint8 image, `px_per_square` pixels per square, white margin around it.

        Pixel (u, v) centre is at board coordinates ((u + 0.5) / k - m, (v + 0.5) / k - m) * square_size with
        k = px_per_square and m = margin_squares.
        """
        import cv2

        k = int(px_per_square)
        m = int(round(margin_squares * k))
        w, h = self.squares_x * k, self.squares_y * k
        if self.kind == "charuco":
            grid = self.cv2_board().generateImage((w, h), marginSize=0, borderBits=1)
        else:
            c, r = np.meshgrid(np.arange(w) // k, np.arange(h) // k)
            grid = np.where((c + r) % 2 == 0, 0, 255).astype(np.uint8)
        return cv2.copyMakeBorder(grid, m, m, m, m, cv2.BORDER_CONSTANT, value=255)

    def to_dict(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None} | {"spec": self.spec}


def parse_target(spec: str) -> Board:
    """Parse a board spec string (`bubblebox_core.target_spec`)."""
    return Board(*spec_fields(parse_target_spec(spec)))


def board_from_dict(d: dict, source: str = "board") -> Board:
    """A Board from `Board.to_dict()` fields or from `{"spec": ...}`; `source` names the file in errors."""
    if not isinstance(d, dict):
        raise TargetSpecError(f"{source}: expected a mapping with 'spec' or 'kind', 'squares_x', ...")
    fields = ("kind", "squares_x", "squares_y", "square_size")
    if all(k in d for k in fields):
        for k in ("squares_x", "squares_y"):
            if isinstance(d[k], bool) or not isinstance(d[k], int):
                raise TargetSpecError(f"{source}: field {k!r} must be an integer (squares), got {d[k]!r}")
        for k in ("square_size", "marker_size"):
            v = d.get(k)
            if (k == "square_size" or v is not None) and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise TargetSpecError(f"{source}: field {k!r} must be a number (metres), got {v!r}")
        if d.get("dictionary") is not None and not isinstance(d["dictionary"], str):
            raise TargetSpecError(f"{source}: field 'dictionary' must be an ArUco dictionary name like DICT_5X5_100")
        try:
            b = Board(str(d["kind"]), int(d["squares_x"]), int(d["squares_y"]), float(d["square_size"]),
                      None if d.get("marker_size") is None else float(d["marker_size"]), d.get("dictionary"))
        except (TypeError, ValueError) as e:
            msg = str(e)
            raise TargetSpecError(msg if msg.startswith(source) else f"{source}: {msg}") from None
        try:
            same = "spec" not in d or parse_target(str(d["spec"])) == b
        except TargetSpecError as e:
            raise TargetSpecError(f"{source}: field 'spec': {e}") from None
        if not same:
            raise TargetSpecError(f"{source}: field 'spec' ({d['spec']}) disagrees with the other fields "
                                  f"({b.spec}); fix or remove one of them")
        return b
    if "spec" in d:
        try:
            return parse_target(str(d["spec"]))
        except TargetSpecError as e:
            raise TargetSpecError(f"{source}: field 'spec': {e}") from None
    missing = [k for k in fields if k not in d]
    raise TargetSpecError(f"{source}: missing field(s) {missing}; give 'spec' or all of {list(fields)}")


def load_target(spec_or_path) -> Board:
    """A Board from a spec string or a board file (.json, .yaml, .yml)."""
    import os
    from pathlib import Path

    if isinstance(spec_or_path, Board):
        return spec_or_path
    s = os.fspath(spec_or_path)
    p = Path(s)
    if p.suffix.lower() in (".json", ".yaml", ".yml"):
        if not p.is_file():
            raise TargetSpecError(f"{p}: board file not found")
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise TargetSpecError(f"{p}: cannot read the board file ({e})") from None
        try:
            if p.suffix.lower() == ".json":
                import json

                d = json.loads(text)
            else:
                import yaml

                d = yaml.safe_load(text)
        except Exception as e:  # noqa: BLE001 - any parse error is the user's file
            raise TargetSpecError(f"{p}: cannot parse board file ({e})") from None
        return board_from_dict(d, source=str(p))
    return parse_target(s)


def save_target(board: Board, path) -> "Path":
    """Write a board file (.json or .yaml) atomically."""
    from pathlib import Path

    path = Path(path)
    if path.suffix.lower() == ".json":
        return atomic_write_json(path, board.to_dict())
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        return atomic_write_text(path, yaml.safe_dump(board.to_dict(), sort_keys=False))
    raise TargetSpecError(f"{path}: board files end in .json, .yaml or .yml")


PRINT_MARGIN_M = 0.015  # white margin around the grid, also holds the label and the scale bar


def print_board(board: Board, out, *, dpi: float = 300.0, px_per_mm: float | None = None) -> "Path":
    """Write a print-ready board: PDF or SVG at exact physical size, or PNG at `dpi` (dots per inch).

    The page is the square grid plus a margin of 15 mm at the sides and top and 25 mm at the bottom, which
    holds a 100 mm scale bar and the spec string. Print at 100 % ("actual size"), then measure the bar.
    """
    import io
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    fmt = out.suffix.lower().lstrip(".")
    if fmt not in ("pdf", "svg", "png"):
        raise TargetSpecError(f"{out}: output must end in .pdf, .svg or .png")
    gw, gh = board.size_m
    bar = 0.100
    stacked = gw < bar + 0.09  # narrow board: the label goes under the scale bar
    m, bottom = PRINT_MARGIN_M, (0.040 if stacked else 0.025)
    pw = max(gw + 2 * m, bar + 2 * m)
    ph = gh + m + bottom
    fig = plt.figure(figsize=(pw / 0.0254, ph / 0.0254))
    ax = fig.add_axes((0, 0, 1, 1))  # page metres, origin at the top-left of the page, y down
    ax.set_xlim(0, pw)
    ax.set_ylim(ph, 0)
    ax.axis("off")
    x0 = (pw - gw) / 2
    _draw_pattern(ax, board, x0, m)
    yb = m + gh + 0.008
    xb = (pw - bar) / 2 if stacked else x0
    ax.add_patch(plt.Rectangle((xb, yb), bar, 0.003, color="black", lw=0))
    for t in np.arange(0, bar + 1e-9, 0.01):
        ax.plot([xb + t, xb + t], [yb, yb + (0.005 if t in (0, bar) else 0.004)], color="black", lw=0.5)
    ax.text(xb + bar / 2, yb + 0.0065, "100 mm", ha="center", va="top", fontsize=7)
    xl, yl, ha = (pw / 2, yb + 0.013, "center") if stacked else (x0 + gw, yb, "right")
    ax.text(xl, yl, board.spec, ha=ha, va="top", fontsize=8, family="monospace")
    ax.text(xl, yl + 0.006, f"{board.inner_x} x {board.inner_y} inner corners, square "
            f"{board.square_size * 1000:g} mm" + (f", marker {board.marker_size * 1000:g} mm"
                                                  if board.kind == "charuco" else "")
            + " - print at 100 %", ha=ha, va="top", fontsize=5)
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=dpi, metadata=None if fmt == "png" else {"Title": board.spec})
    plt.close(fig)
    return atomic_write_bytes(out, buf.getvalue())


def _draw_pattern(ax, board: Board, x0: float, y0: float) -> None:
    """Vector drawing of the board at exact size: black squares as rectangles, each ArUco marker as its
    own bit raster (one image pixel per bit) placed at its exact position. Page metres, y down."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Rectangle

    s = board.square_size
    if board.kind == "charuco":  # every white square holds a marker, every other square is black
        cb = board.cv2_board()
        centres = np.array([np.asarray(c, float).reshape(-1, 3)[:, :2].mean(axis=0) for c in cb.getObjPoints()])
        white = {(int(y // s), int(x // s)) for x, y in centres}
        black = [(r, c) for r in range(board.squares_y) for c in range(board.squares_x) if (r, c) not in white]
    else:  # as Board.image: square (0, 0) black
        black = [(r, c) for r in range(board.squares_y) for c in range(board.squares_x) if (r + c) % 2 == 0]
    rects = [Rectangle((x0 + c * s, y0 + r * s), s, s) for r, c in black]
    ax.add_collection(PatchCollection(rects, facecolor="black", edgecolor="none", antialiased=False))
    if board.kind != "charuco":
        return
    import cv2

    cb = board.cv2_board()
    dictionary = cb.getDictionary()
    nbits = dictionary.markerSize + 2
    for mid, corners in zip(np.asarray(cb.getIds()).reshape(-1), cb.getObjPoints()):
        c = np.asarray(corners, float).reshape(-1, 3)
        bits = cv2.aruco.generateImageMarker(dictionary, int(mid), nbits, borderBits=1)
        xa, xb = c[:, 0].min(), c[:, 0].max()
        ya, yb = c[:, 1].min(), c[:, 1].max()
        ax.imshow(bits, cmap="gray", vmin=0, vmax=255, interpolation="none",  # raw bits in PDF/SVG
                  extent=(x0 + xa, x0 + xb, y0 + yb, y0 + ya))
