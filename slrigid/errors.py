"""foundation layer: the exception hierarchy of slrigid (input errors exit 2, solve errors 1).

Every error a user can cause by bad input is a :class:`SlrigidError`; the CLI maps
:class:`InputError` (and subclasses) to exit code 2 and :class:`SolveError` to exit code 1.
Messages name the file and the key path (``setup.yaml: frames[2].joint.axis: ...``).
"""

from __future__ import annotations


class SlrigidError(Exception):
    """Base class of every error slrigid raises on purpose."""


class InputError(SlrigidError, ValueError):
    """Bad input: a malformed file, an inconsistent setup, a bad command-line value (exit 2)."""


class ConfigError(InputError):
    """A setup or observations file does not follow FORMATS.md."""

    def __init__(self, file: str, key: str, message: str):
        self.file = file
        self.key = key
        self.detail = message
        where = f"{file}: {key}" if key else file
        super().__init__(f"{where}: {message}")


class KinematicTreeError(ConfigError):
    """The frames do not form a tree rooted at ``world`` (cycle, second root, unknown parent)."""


class UndeterminedError(InputError):
    """The data cannot determine some unknown of the rig (exit 2, with a report)."""


class SolveError(SlrigidError, RuntimeError):
    """The solver did not converge, diverged or produced non-finite values (exit 1)."""

    def __init__(self, message: str, state: dict | None = None, *, reason: str | None = None):
        self.state = state or {}
        #: why the solve failed, without the solver's last state (the whole message when the
        #: two are not told apart): what a restart reports of a failed attempt
        self.reason = message if reason is None else reason
        super().__init__(message)
