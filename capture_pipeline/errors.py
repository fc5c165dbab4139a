"""The project's error hierarchy, caught once in the CLI.

Every message is one line that names the file, field, camera or frame involved and
what was expected.  ``exit_code`` is what the CLI exits with.
"""

from __future__ import annotations


class PipelineError(Exception):
    """Base class of every error the pipeline raises on purpose."""

    exit_code = 1


class ConfigError(PipelineError):
    """A workspace, CLI option or stage config is wrong; nothing has run yet."""

    exit_code = 2


class InputError(PipelineError):
    """Input data (a capture, a session, a mesh folder) breaks a rule of its format."""

    exit_code = 2


class StoreError(PipelineError):
    """The artifact store is missing or corrupt, or an id or ref names nothing in it."""

    exit_code = 3


class CorruptError(StoreError):
    """Stored bytes do not match their digest (or are gone): nothing was handed out."""


class StageError(PipelineError):
    """A stage failed for a reason other than bad input (e.g. it did not converge)."""

    exit_code = 4
