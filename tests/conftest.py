"""Shared test setup. Test files mirror the packages (tests/core, tests/ctrl, tests/firmware, tests/cal/<package>);
the helpers every folder uses (scenes, fake cameras, the firmware in simavr, a real sshd) live beside this file
and are importable by name (`pythonpath` in pyproject.toml)."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
