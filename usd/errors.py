"""The one error type users see: every dwg tool turns a :class:`DwgError` into one line and exit 2."""
from __future__ import annotations


class DwgError(ValueError):
    """Bad input or an output that cannot be written; the message names the file, the field and the fix.

    A ``ValueError`` so callers that caught ``ValueError`` keep working. Bugs inside dwg are other
    exceptions and keep their traceback.
    """

    @classmethod
    def at(cls, file, field: str, problem: str, fix: str) -> "DwgError":
        """The error as one line: ``file: field: problem; fix``."""
        return cls(f"{file}: {field}: {problem}; {fix}")


class AssetError(DwgError):
    """An avatar file is malformed or cannot be written (the message names file, field and fix)."""
