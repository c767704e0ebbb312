"""The ``trajbackdoor`` command line: :mod:`trajbackdoor.cli.app` and one module per command group."""

from __future__ import annotations

from trajbackdoor.cli.app import main

__all__ = ["main"]
