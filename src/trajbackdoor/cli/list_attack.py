"""``trajbackdoor list triggers|responses``: the registered triggers and TARs with their parameters."""

from __future__ import annotations

from rich.table import Table

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console


def register(app: CliApp) -> None:
    group = app.group("list", "List the registered components.")

    @group.command("triggers")
    def list_triggers() -> None:
        """Triggers (use with `trajbackdoor poison --trigger NAME`), their parameters and defaults."""
        from trajbackdoor.attack.triggers import TRIGGERS, describe_trigger

        table = _table("name", "modes", "parameters (defaults)", "what it is")
        for name, cls in TRIGGERS.items():
            info = describe_trigger(cls)
            params = "\n".join(f"{k}={v}" for k, v in info["params"].items())
            table.add_row(name, "\n".join(cls.modes), params, info["description"])
        make_console().print(table)

    @group.command("responses")
    def list_responses() -> None:
        """Trigger-activated responses (use with `trajbackdoor poison --response NAME`) and their parameters."""
        from trajbackdoor.attack.responses import RESPONSES, describe_response

        table = _table("name", "parameters (defaults)", "what it is")
        for name, cls in RESPONSES.items():
            info = describe_response(cls)
            params = "\n".join(f"{k}={v}" for k, v in info["params"].items())
            table.add_row(name, params, info["description"])
        make_console().print(table)


def _table(*headers: str) -> Table:
    """A table whose cells wrap (one parameter a line) or fold, never cut with an ellipsis at 80 columns."""
    table = Table(show_lines=True)
    for header in headers:
        table.add_column(header, overflow="fold")
    return table
