"""MAVLink 2 signing moved to :mod:`sitl.signing` (the base layer: both links and both
processes sign). These names stay importable from here for the command line (``scripts/``)
until it imports :mod:`sitl.signing`; nothing else should."""

from sitl.signing import KEY_ENV, Signing, SigningKeyError  # noqa: F401

__all__ = ["KEY_ENV", "Signing", "SigningKeyError"]
