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

    exit_code = 16


class CacheError(IgaError):
    """A feature cache that is missing, foreign, corrupt or of the wrong shape."""

    exit_code = 4


class CheckpointError(IgaError):
    """A checkpoint step whose files do not match the sha256 recorded when it was saved."""

    exit_code = 18


class DiskFullError(IgaError):
    """A write that failed for lack of space (ENOSPC/EDQUOT); what was on disk before is intact."""

    exit_code = 19


class RunDirError(IgaError):
    """A run directory that exists without --resume/--overwrite, or cannot be resumed."""

    exit_code = 5


class TrainingDiverged(IgaError):
    """A non-finite loss; the last good checkpoint is kept."""

    exit_code = 6


class InputError(IgaError):
    """An input file or array that cannot be used: missing, corrupt, wrong dtype or channels."""

    exit_code = 17


class EncoderError(IgaError):
    """An unknown encoder spec, or weights that cannot be found or loaded (e.g. offline)."""

    exit_code = 7


# --- export and robot-side errors. Each kind of bad input has its own exit code so a
# robot supervisor can tell "refused for safety" (3) from "the camera sent garbage" (10/11/13).
# 7 is left to the encoders; 15 is a robot that rejected a motion.


class SafetyRefusal(IgaError):
    """An action outside the workspace, or built from too few valid depth pixels: not executed."""

    exit_code = 3


class BundleError(IgaError):
    """An export bundle that is missing files, tampered with (sha256) or internally mismatched."""

    exit_code = 8


class ExportError(IgaError):
    """An export whose ONNX model does not match the reference (parity check failed)."""

    exit_code = 9


class ImageError(IgaError):
    """An RGB image of the wrong dtype, channel count or size, or one that cannot be read."""

    exit_code = 10


class DepthError(IgaError):
    """A depth image that is all zeros, non-finite, of the wrong size or in the wrong units."""

    exit_code = 11


class InstructionError(IgaError):
    """An empty or over-long instruction, or one not in a table-only bundle."""

    exit_code = 12


class CameraError(IgaError):
    """Camera intrinsics/extrinsics that are missing, malformed or do not match the image."""

    exit_code = 13


class PlannerError(IgaError):
    """A planner that cannot produce a decision (the LLM planner falls back to rules instead)."""

    exit_code = 14
