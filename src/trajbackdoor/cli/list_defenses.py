"""``trajbackdoor list defenses``: the registered defenses, their kind and their options."""

from __future__ import annotations

from rich.table import Table

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console, show_value


def register(app: CliApp) -> None:
    group = app.group("list", "List the registered components.")

    @group.command("defenses")
    def list_defenses() -> None:
        """Defenses (run with `trajbackdoor defend NAME`), with their kind, options and defaults."""
        from trajbackdoor.defenses.base import load_defenses

        table = Table("name (kind)", "needs run", "options (defaults)", "what it does")
        for name, cls in sorted(load_defenses().items()):
            fields = cls.Options.model_fields
            # a default from a factory (a list) is shown as its value, not pydantic's PydanticUndefined
            options = ", ".join(
                f"{key}={show_value(field.get_default(call_default_factory=True))}" for key, field in fields.items()
            )
            table.add_row(f"{name}\n({cls.kind})", "yes" if cls.needs_run else "no", options, cls.description())
        make_console().print(table)
