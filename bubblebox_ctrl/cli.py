"""`bubblebox-ctrl`: the instrument side (trigger box, cameras, capture, video sync)."""
from __future__ import annotations

from bubblebox_core.cli import run_cli
from bubblebox_ctrl import __version__

# (subcommand, module). Each module: HELP, add_arguments(parser), run(args) -> exit code.
COMMANDS: list[tuple[str, str]] = [
    ("session-info", "bubblebox_ctrl.commands.session_info"),
    ("cameras", "bubblebox_ctrl.commands.cameras"),
    ("capture", "bubblebox_ctrl.commands.capture"),
    ("sync-videos", "bubblebox_ctrl.commands.sync_videos"),
    ("status", "bubblebox_ctrl.commands.trigger_status"),
    ("set", "bubblebox_ctrl.commands.trigger_set"),
    ("start", "bubblebox_ctrl.commands.trigger_start"),
    ("stop", "bubblebox_ctrl.commands.trigger_stop"),
    ("flash", "bubblebox_ctrl.commands.trigger_flash"),
    ("save", "bubblebox_ctrl.commands.trigger_save"),
    ("console", "bubblebox_ctrl.commands.trigger_console"),
]


def main(argv=None) -> int:
    return run_cli("bubblebox-ctrl", "Bubble Box instrument control: trigger/LED box, GigE cameras, capture.",
                   COMMANDS, __version__, argv)


if __name__ == "__main__":
    raise SystemExit(main())
