"""`bubblebox-cal target`: print-ready boards and board files."""
from __future__ import annotations

from bubblebox_core.arg_types import number_in

JSON_OUTPUT = False  # --json is on each action
HELP = "calibration boards: print one at exact scale (PDF/SVG/PNG), write or show a board file"
DESCRIPTION = """Calibration boards from a spec string or board file.

  bubblebox-cal target print checkerboard:9x6:0.025 --out board.pdf
  bubblebox-cal target print charuco:10x7:0.030:0.022:DICT_5X5_100 --out board.png --dpi 600
  bubblebox-cal target save charuco:10x7:0.030:0.022:DICT_5X5_100 --out board.yaml
  bubblebox-cal target show board.yaml

PDF and SVG pages have the exact physical size of the board plus a margin with a 100 mm scale bar and the
spec string; print at 100 % ("actual size") and check the bar with a ruler."""


def add_arguments(p):
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    pr = sub.add_parser("print", help="write a print-ready PDF, SVG or PNG")
    pr.add_argument("spec", metavar="SPEC", help="spec string or board file (.json/.yaml)")
    pr.add_argument("--out", required=True, help="output file: .pdf, .svg or .png")
    pr.add_argument("--dpi", type=number_in(float, 10, 2400), default=300.0, help="PNG resolution in dots per inch (default 300)")
    sv = sub.add_parser("save", help="write a board file (.json or .yaml)")
    sv.add_argument("spec", metavar="SPEC")
    sv.add_argument("--out", required=True)
    sh = sub.add_parser("show", help="print a board's parameters")
    sh.add_argument("spec", metavar="SPEC")
    for q in (pr, sv, sh):
        q.add_argument("--json", action="store_true", help="print a JSON document for scripts")


def run(args) -> int:
    from bubblebox_cal.calibration.targets import load_target, print_board, save_target
    from bubblebox_core.cli import emit

    board = load_target(args.spec)
    if args.action == "print":
        path = print_board(board, args.out, dpi=args.dpi)
        w, h = board.size_m
        emit(args, {"board": board.to_dict(), "out": str(path)},
             f"{path}: {board.spec}, grid {w * 1000:g} x {h * 1000:g} mm; print at 100 % and check the "
             "100 mm bar")
    elif args.action == "save":
        path = save_target(board, args.out)
        emit(args, {"board": board.to_dict(), "out": str(path)}, f"{path}: {board.spec}")
    else:
        w, h = board.size_m
        emit(args, {"board": board.to_dict(), "inner_corners": [board.inner_x, board.inner_y],
                    "size_m": [w, h]},
             f"{board.spec}: {board.kind}, {board.squares_x} x {board.squares_y} squares of "
             f"{board.square_size * 1000:g} mm, {board.inner_x} x {board.inner_y} inner corners, "
             f"grid {w * 1000:g} x {h * 1000:g} mm")
    return 0
