"""The project's one error root. The CLI layer maps each class to its exit code once (`bubblebox_core.cli`).

- `InputError` (exit 2): bad input from the user; the message names the file, the field and the fix.
  Also a `ValueError`, so code that validates values can catch it as one.
- `CheckFailed` (exit 1): a check ran and its verdict is FAIL.
- `HardwareError` (exit 2): a device (camera, trigger box) is missing, silent, lost or refused a request.

Every error the project raises on purpose derives from `BubbleboxError`; anything else reaching the CLI is a
bug, reported as such (`EXIT_INTERNAL`).
"""
from __future__ import annotations

EXIT_OK = 0
EXIT_CHECK_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERNAL = 70  # sysexits.h EX_SOFTWARE: an internal error, never a verdict


class BubbleboxError(Exception):
    """Root of every error the project raises on purpose."""
    exit_code = EXIT_USAGE


class InputError(BubbleboxError, ValueError):
    """Bad input from the user: the message names the file, the field and the fix. Exit code 2."""
    exit_code = EXIT_USAGE


class CheckFailed(BubbleboxError):
    """A check ran and failed (verdict FAIL). Exit code 1."""
    exit_code = EXIT_CHECK_FAILED


class HardwareError(BubbleboxError):
    """A device is missing, silent, lost, or did not do what was asked. Exit code 2."""
    exit_code = EXIT_USAGE


class MissingDependency(InputError):
    """An optional package this request needs is not installed; the message gives the install command. Exit 2."""


MRCAL_INSTALL = "pip install --no-deps mrcal==2.5.2.post1 numpysane gnuplotlib"


def require_mrcal(purpose: str):
    """Import and return mrcal, or raise MissingDependency naming `purpose` and the install command.

    mrcal is optional: its package metadata pulls a GUI toolkit that does not build, so `pip install bubblebox`
    leaves it out (see the README, "Installing").
    """
    import importlib

    try:
        return importlib.import_module("mrcal")
    except ImportError:
        raise MissingDependency(f"{purpose} needs mrcal, which is not installed; install it with: "
                                f"{MRCAL_INSTALL}") from None


DASK_INSTALL = 'pip install "bubblebox[cluster]"  (or: pip install "dask[distributed]")'


def require_dask_distributed(purpose: str):
    """Import and return `distributed` (Dask's cluster scheduler), or raise MissingDependency naming `purpose`
    and the install command. Optional: only `reconstruct-batch` needs it (the `cluster` extra)."""
    import importlib

    try:
        return importlib.import_module("distributed")
    except ImportError:
        raise MissingDependency(f"{purpose} needs Dask distributed, which is not installed; install it with: "
                                f"{DASK_INSTALL}") from None


__all__ = ["BubbleboxError", "InputError", "CheckFailed", "HardwareError", "MissingDependency", "MRCAL_INSTALL",
           "require_mrcal", "DASK_INSTALL", "require_dask_distributed",
           "EXIT_OK", "EXIT_CHECK_FAILED", "EXIT_USAGE", "EXIT_INTERNAL"]
