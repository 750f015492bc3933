"""Shared by every test: the logging set-up a test leaves behind is undone after it."""

from __future__ import annotations

import logging
from typing import Iterator

import pytest


@pytest.fixture(autouse=True)
def _undo_console_logging() -> Iterator[None]:
    """A `courtside` command called in-process (appliance.cli.main) sets the root logger up for a
    console: INFO, and a handler on the stderr of the moment, which is that test's capture and is
    closed after it. Left in place, every later log line of every thread fails to write and prints
    a traceback instead; in a daemon under test, enough work to make its capture drop frames."""
    root = logging.getLogger()
    before, level = {id(h) for h in root.handlers}, root.level
    yield
    for h in list(root.handlers):
        if id(h) not in before and type(h) is logging.StreamHandler:  # not pytest's own (subclasses)
            root.removeHandler(h)
    root.setLevel(level)
