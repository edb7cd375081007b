"""One exception family: every error the tool reports to a user is a `CalibError`.

Each message says what is wrong and what to do; the CLI prints it as one line and exits 2.
"""

from __future__ import annotations


class CalibError(Exception):
    """Root of every user-facing error (exit code 2)."""

    exit_code = 2


class BagError(CalibError):
    """A bag cannot be read: not a bag, truncated, corrupt or empty."""


class TopicError(CalibError):
    """A required topic is missing or ambiguous."""


class InputError(CalibError):
    """A user-supplied file or option is invalid."""


class ArtifactError(CalibError):
    """A work-directory artifact is missing, stale or cannot be written."""


class DegenerateError(CalibError):
    """Correspondences cannot determine a calibration (too few, collinear, clustered, ...)."""


class AmbiguousError(CalibError):
    """The detections do not determine a calibration: too little evidence, or two answers explain them alike.

    Exit code 4, so that a script can tell "record more data" from a bad input (2) or a failed gate (1)."""

    exit_code = 4


class WorkerError(CalibError):
    """The LiDAR worker process of the detect stage died or could not start."""


class ModelError(CalibError):
    """A model checkpoint is missing, corrupt or does not fit its configuration."""


class QualityGateError(Exception):
    """A CI quality gate failed (exit code 1); not a usage error."""

    exit_code = 1
