"""Exception types shared by every layer.

Every error a user can cause carries a one-line message that names the offending input, so the CLI
can print it as is and exit with code 2.
"""

from __future__ import annotations


class FbnavError(Exception):
    """Base class of every error fbnav raises on purpose."""


class InputError(FbnavError, ValueError):
    """A file, argument or sample that cannot be used (missing, malformed, out of range)."""


class InvalidSampleError(InputError):
    """A sample with NaN/inf or out-of-range values; the estimator state is left untouched."""


class OutOfOrderError(InputError):
    """A sample older than one already processed."""


class ConfigError(InputError):
    """A configuration file or value that makes no sense."""


class MapError(InputError):
    """A map that cannot be loaded (unreadable image, bad corners, empty tile list)."""


class MissingStreamError(InputError):
    """A log lacks a stream that the requested job needs (e.g. no ATTITUDE)."""
