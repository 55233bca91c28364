"""The one exception type that reaches the user as a one-line error (exit code 2)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["NotImplementedStage", "UserError"]


class UserError(Exception):
    """Bad input or a refused operation: printed as ``error: <path>: <reason>``, exit code 2.

    Raise it wherever input from the user (a file, a folder, a config value) is wrong. Never
    raise it for a bug in the pipeline itself: those keep their traceback.
    """

    def __init__(self, path: str | Path | None, reason: str) -> None:
        self.path = None if path is None else str(path)
        self.reason = reason
        super().__init__(self.one_line())

    def one_line(self) -> str:
        text = self.reason if self.path is None else f"{self.path}: {self.reason}"
        return " ".join(text.split())  # always a single line


class NotImplementedStage(UserError):
    """A command whose stage does not exist yet: it says so instead of pretending."""

    def __init__(self, command: str) -> None:
        super().__init__(None, f"'{command}' is not implemented yet in this version of the pipeline")
