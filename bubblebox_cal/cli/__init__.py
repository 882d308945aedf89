"""`bubblebox-cal`: calibration, validation, deployment and reconstruction."""
from __future__ import annotations

from bubblebox_cal import __version__
from bubblebox_core.cli import run_cli

# (subcommand, module). Each module: HELP, add_arguments(parser), run(args) -> exit code.
COMMANDS: list[tuple[str, str]] = [
    ("demo", "bubblebox_cal.cli.demo"),
    ("simulate", "bubblebox_cal.cli.simulate"),
    ("target", "bubblebox_cal.cli.target"),
    ("detect", "bubblebox_cal.cli.detect"),
    ("caustic-check", "bubblebox_cal.cli.caustic_check"),
    ("intrinsics", "bubblebox_cal.cli.intrinsics"),
    ("housing", "bubblebox_cal.cli.housing"),
    ("stereo", "bubblebox_cal.cli.stereo"),
    ("solve", "bubblebox_cal.cli.solve"),
    ("bundle", "bubblebox_cal.cli.bundle"),
    ("validate", "bubblebox_cal.cli.validate"),
    ("deploy", "bubblebox_cal.cli.deploy"),
    ("deployed", "bubblebox_cal.cli.deployed"),
    ("water-index", "bubblebox_cal.cli.water_index"),
    ("lens-convert", "bubblebox_cal.cli.lens_convert"),
    ("simulate-bubbles", "bubblebox_cal.cli.simulate_bubbles"),
    ("reconstruct", "bubblebox_cal.cli.reconstruct"),
    ("reconstruct-batch", "bubblebox_cal.cli.reconstruct_batch"),
    ("health", "bubblebox_cal.cli.health"),
]


def main(argv=None) -> int:
    return run_cli("bubblebox-cal", "Bubble Box calibration workbench.", COMMANDS, __version__, argv)
__all__ = ["COMMANDS", "main"]
