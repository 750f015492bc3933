"""Typed errors shared by every part of courtside, and the exit codes the CLI maps them to.

Library code raises these; only the CLI prints them. Every error a user can cause carries a
`hint` that says what to do next.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_UNAVAILABLE = 69  # EX_UNAVAILABLE: hardware (camera, serial port) not there
EXIT_CONFIG = 78  # EX_CONFIG: the configuration is wrong; systemd must not restart-loop on it


class CourtsideError(Exception):
    """Base of all errors courtside raises on purpose."""

    exit_code: int = EXIT_FAILURE

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        if self.hint:
            return f"{self.message} ({self.hint})"
        return self.message


class UsageError(CourtsideError):
    exit_code = EXIT_USAGE


class ConfigError(CourtsideError):
    """One or more configuration problems; `problems` lists every one found."""

    exit_code = EXIT_CONFIG

    def __init__(self, message: str, hint: str | None = None, problems: list[str] | None = None) -> None:
        super().__init__(message, hint)
        self.problems = list(problems or [])


class HardwareUnavailable(CourtsideError):
    exit_code = EXIT_UNAVAILABLE
