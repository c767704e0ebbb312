"""``trajbackdoor list triggers|responses``: the registered triggers and TARs with their parameters."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

from trajbackdoor.cli import CliApp


def register(app: CliApp) -> None:
    group = app.group("list", "List the registered components.")

    @group.command("triggers")
    def list_triggers() -> None:
        """Triggers (use with `trajbackdoor poison --trigger NAME`), their parameters and defaults."""
        from trajbackdoor.attack.triggers import TRIGGERS, describe_trigger

        table = Table("name", "modes", "parameters (defaults)", "what it is")
        for name, cls in TRIGGERS.items():
            info = describe_trigger(cls)
            params = ", ".join(f"{k}={v}" for k, v in info["params"].items())
            table.add_row(name, "/".join(cls.modes), params, info["description"])
        Console().print(table)

    @group.command("responses")
    def list_responses() -> None:
        """Trigger-activated responses (use with `trajbackdoor poison --response NAME`) and their parameters."""
        from trajbackdoor.attack.responses import RESPONSES, describe_response

        table = Table("name", "parameters (defaults)", "what it is")
        for name, cls in RESPONSES.items():
            info = describe_response(cls)
            params = ", ".join(f"{k}={v}" for k, v in info["params"].items())
            table.add_row(name, params, info["description"])
        Console().print(table)
