"""Errors raised when a bundle cannot be read, trusted or deployed. Messages name the file, the field, the fix."""
from bubblebox_core.errors import InputError


class BundleError(InputError):
    """A bundle file is missing, unreadable or does not follow the schema."""


class BundleCorruptError(BundleError):
    """The content SHA-256 inside the bundle does not match its content (corruption or a hand edit)."""


class BundleVersionError(BundleError):
    """The bundle's format version is unknown to this software (newer, or no migration exists)."""


class BundleNotValidatedError(BundleError):
    """The bundle's verdict is NOT_VALIDATED or FAIL and the caller did not allow it."""
