"""One error type that the CLI turns into a one-line message and an exit code.

Library code raises `IgaError` (or a subclass) with a message that names the file, the field,
and what was expected against what was found. `iga_jax.cli` prints it without a traceback.
"""

from __future__ import annotations


class IgaError(Exception):
    """A user-facing error: printed as one line, exit code `exit_code`."""

    exit_code = 2

    def __init__(self, message: str, *, exit_code: int | None = None):
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = exit_code


class ConfigError(IgaError):
    """Unknown config name, unknown field or a value of the wrong type."""

    exit_code = 2


class DatasetError(IgaError):
    """A dataset (format v1) that is missing, of another format, or fails validation; bad importer input."""

    exit_code = 3


class CacheError(IgaError):
    """A feature cache that is missing, foreign, corrupt or of the wrong shape."""

    exit_code = 4


class CheckpointError(IgaError):
    """A checkpoint step whose files do not match the sha256 recorded when it was saved."""

    exit_code = 16


class DiskFullError(IgaError):
    """A write that failed for lack of space (ENOSPC/EDQUOT); what was on disk before is intact."""

    exit_code = 17


class RunDirError(IgaError):
    """A run directory that exists without --resume/--overwrite, or cannot be resumed."""

    exit_code = 5


class TrainingDiverged(IgaError):
    """A non-finite loss; the last good checkpoint is kept."""

    exit_code = 6


class InputError(IgaError):
    """An input file or array that cannot be used: missing, corrupt, wrong dtype or channels."""

    exit_code = 3


class EncoderError(IgaError):
    """An unknown encoder spec, or weights that cannot be found or loaded (e.g. offline)."""

    exit_code = 7
