"""Board specs, board files and print-ready output at exact physical scale."""
import json
import re

import cv2
import numpy as np
import pytest

from bubblebox_cal.calibration.targets import (
    PRINT_MARGIN_M,
    TargetSpecError,
    board_from_dict,
    load_target,
    parse_target,
    print_board,
    save_target,
)
from bubblebox_cal.cli import main

CHARUCO = "charuco:10x7:0.03:0.022:DICT_5X5_100"


@pytest.mark.parametrize("ext", ["json", "yaml"])
def test_board_file_round_trip(tmp_path, ext):
    b = parse_target(CHARUCO)
    p = save_target(b, tmp_path / f"board.{ext}")
    assert load_target(p) == b
    (tmp_path / f"s.{ext}").write_text(json.dumps({"spec": "checkerboard:9x6:0.025"}))
    assert load_target(tmp_path / f"s.{ext}") == parse_target("checkerboard:9x6:0.025")


def test_board_file_errors_name_the_file_and_field(tmp_path):
    p = tmp_path / "b.yaml"
    p.write_text("kind: charuco\nsquares_x: 10\n")
    with pytest.raises(TargetSpecError, match=r"b\.yaml.*missing field.*squares_y"):
        load_target(p)
    p.write_text("kind: charuco\nsquares_x: 10\nsquares_y: 7\nsquare_size: 0.03\nmarker_size: 0.022\n"
                 "dictionary: DICT_5X5_100\nspec: charuco:7x10:0.03:0.022:DICT_5X5_100\n")
    with pytest.raises(TargetSpecError, match="disagrees"):
        load_target(p)
    with pytest.raises(TargetSpecError, match="not found"):
        load_target(tmp_path / "missing.json")
    with pytest.raises(TargetSpecError, match="expected"):
        board_from_dict([1, 2])


def test_pdf_and_svg_have_exact_physical_size(tmp_path):
    b = parse_target(CHARUCO)
    w_m = b.size_m[0] + 2 * PRINT_MARGIN_M
    h_m = b.size_m[1] + PRINT_MARGIN_M + 0.025
    pdf = print_board(b, tmp_path / "b.pdf").read_bytes()
    box = [float(x) for x in re.search(rb"/MediaBox \[\s*([\d. ]+)\]", pdf)[1].split()]
    assert box[2] == pytest.approx(w_m / 0.0254 * 72, abs=0.01)
    assert box[3] == pytest.approx(h_m / 0.0254 * 72, abs=0.01)
    svg = print_board(b, tmp_path / "b.svg").read_text()
    m = re.search(r'<svg[^>]*width="([\d.]+)pt" height="([\d.]+)pt"', svg)
    assert float(m[1]) == pytest.approx(w_m / 0.0254 * 72, abs=0.01)
    assert float(m[2]) == pytest.approx(h_m / 0.0254 * 72, abs=0.01)
    assert b.spec.encode() in pdf or "charuco" in svg


def test_png_scale_bar_and_squares_measure_true(tmp_path):
    """Measured in the PNG: the corner spacing is square_size at the DPI, the bar is 100 mm."""
    from bubblebox_cal.calibration.board_detection import DetectorSettings, _Detector

    dpi = 200.0
    b = parse_target(CHARUCO)
    path = print_board(b, tmp_path / "b.png", dpi=dpi)
    r = _Detector(b, DetectorSettings()).detect(path)
    assert r["status"] == "found" and len(r["ids"]) == b.n_corners
    px = np.asarray(r["pixels"]).reshape(b.inner_y, b.inner_x, 2)
    step = np.linalg.norm(np.diff(px, axis=1), axis=2).mean()
    assert step == pytest.approx(b.square_size / 0.0254 * dpi, rel=2e-3)
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    grid_bottom = int(px[-1, 0, 1] + 1.1 * step)  # below the grid, above the label
    rows = img[grid_bottom:] < 128
    longest = max(_longest_run(row) for row in rows)
    assert longest == pytest.approx(0.1 / 0.0254 * dpi, abs=3)


def _longest_run(row):
    d = np.diff(np.r_[0, row.astype(int), 0])
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return int((ends - starts).max()) if starts.size else 0


def test_cli_target_print_save_show(tmp_path, capsys):
    assert main(["target", "print", "checkerboard:9x6:0.025", "--out", str(tmp_path / "b.pdf")]) == 0
    assert (tmp_path / "b.pdf").read_bytes().startswith(b"%PDF")
    assert main(["target", "save", CHARUCO, "--out", str(tmp_path / "b.yaml")]) == 0
    capsys.readouterr()
    assert main(["target", "show", str(tmp_path / "b.yaml"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["board"]["spec"] == CHARUCO
    assert main(["target", "print", "charuco:10x7", "--out", str(tmp_path / "x.pdf")]) == 2
    assert "expected" in capsys.readouterr().err
    assert main(["target", "print", CHARUCO, "--out", str(tmp_path / "x.gif")]) == 2
