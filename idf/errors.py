"""The one exception root of the project.

Every error raised on purpose by idf code derives from :class:`IdfError`. Messages name the
argument, the offending value and what was expected.
"""

from __future__ import annotations


class IdfError(Exception):
    """Root of every exception raised by idf (core, protocol and services)."""


class ValidationError(IdfError, ValueError):
    """An argument has the wrong shape, dtype, value range or is not finite."""


class ConfigError(IdfError, ValueError):
    """A configuration file or option is invalid."""


class ModelFormatError(IdfError, ValueError):
    """A model weights file is missing fields, has another architecture or mismatched metadata."""
