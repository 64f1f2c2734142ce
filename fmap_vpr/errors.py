"""Exceptions for user mistakes: the CLI prints them as one line and exits non-zero."""


class FmapVprError(Exception):
    """A user-facing error (bad input, missing file, mismatched data)."""


class WeightsError(FmapVprError):
    """Pretrained weights are missing or do not fit the network."""


class DatabaseMismatchError(FmapVprError):
    """A reference database does not fit the requested backbone, layer or mask."""
