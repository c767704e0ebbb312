"""``trajbackdoor list defenses``: the registered defenses, their kind and their options."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

from trajbackdoor.cli.app import CliApp


def register(app: CliApp) -> None:
    group = app.group("list", "List the registered components.")

    @group.command("defenses")
    def list_defenses() -> None:
        """Defenses (run with `trajbackdoor defend NAME`), with their kind, options and defaults."""
        from trajbackdoor.defenses.base import load_defenses

        table = Table("name (kind)", "needs run", "options (defaults)", "what it does")
        for name, cls in sorted(load_defenses().items()):
            fields = cls.Options.model_fields
            options = ", ".join(f"{key}={_short(field.default)}" for key, field in fields.items())
            table.add_row(f"{name}\n({cls.kind})", "yes" if cls.needs_run else "no", options, cls.description())
        Console().print(table)


def _short(value: object) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)
