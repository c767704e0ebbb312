"""``trajbackdoor list defenses``: the registered data-side defenses and their options."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

from trajbackdoor.cli import CliApp
from trajbackdoor.defenses.base import load_defenses


def register(app: CliApp) -> None:
    group = app.group("list", "List the registered components.")

    @group.command("defenses")
    def list_defenses() -> None:
        """Data-side defenses (run with `trajbackdoor defend NAME`), with their options and defaults."""
        table = Table("name", "needs run", "options (defaults)", "what it does")
        for name, cls in sorted(load_defenses().items()):
            fields = cls.Options.model_fields
            options = ", ".join(f"{key}={field.default}" for key, field in fields.items())
            table.add_row(name, "yes" if cls.needs_run else "no", options, cls.description())
        Console().print(table)
