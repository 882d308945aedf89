"""Shared test setup. Test files mirror the packages (tests/core, tests/ctrl, tests/firmware, tests/cal/<package>);
the helpers every folder uses (scenes, fake cameras, the firmware in simavr, a real sshd) live beside this file
and are importable by name (`pythonpath` in pyproject.toml).

Shared fixtures: `fake_cameras` (Aravis fake GigE cameras on loopback addresses, tests/fakecam.py) and `bbsim`
(the real firmware in simavr on a pty, tests/firmware_sim.py)."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

pytest_plugins = ["fakecam", "firmware_sim"]
