"""The ``trajbackdoor`` command line: a thin typer app over the library.

Each module in :mod:`trajbackdoor.commands` defines ``register(app: CliApp)`` and adds its commands
there, so adding a command touches one file. Errors the project raises on purpose
(:class:`~trajbackdoor.errors.TrajBackdoorError`) print one line and exit with status 2; ``--debug``
shows the traceback.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
from dataclasses import dataclass, field

import typer
from rich.console import Console

from trajbackdoor import commands
from trajbackdoor.errors import TrajBackdoorError

console = Console(stderr=True)


@dataclass
class CliApp:
    """The root app and its command groups, handed to every command module."""

    root: typer.Typer
    groups: dict[str, typer.Typer] = field(default_factory=dict)

    def group(self, path: str, help_text: str = "") -> typer.Typer:
        """The sub-command group at ``path`` ("data", "data import", ...), created on first use.

        Groups are attached to their parent when the app is finalised, so modules may ask for the
        same group in any order.
        """
        if path not in self.groups:
            self.groups[path] = typer.Typer(help=help_text, no_args_is_help=True)
        elif help_text and not self.groups[path].info.help:
            self.groups[path].info.help = help_text
        return self.groups[path]

    def finalise(self) -> None:
        for path in sorted(self.groups, key=lambda p: -p.count(" ")):
            parent_path, _, name = path.rpartition(" ")
            parent = self.group(parent_path) if parent_path else self.root
            parent.add_typer(self.groups[path], name=name)


def build_app() -> typer.Typer:
    root = typer.Typer(
        help="Backdoor attacks on trajectory prediction, and defenses against them.",
        no_args_is_help=True,
        pretty_exceptions_enable=False,
        add_completion=False,
    )
    app = CliApp(root)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        module.register(app)
    app.finalise()
    return root


def main(argv: list[str] | None = None) -> None:
    """Entry point: run the app, turning project errors into one line and exit status 2."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    if debug:
        args.remove("--debug")
    try:
        build_app()(args, standalone_mode=False)
    except TrajBackdoorError as exc:
        if debug:
            raise
        console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(2)
    except typer.Abort:
        console.print("aborted")
        sys.exit(130)
    except Exception as exc:  # click usage errors
        import click

        if isinstance(exc, click.exceptions.ClickException):
            exc.show()
            sys.exit(2)
        if isinstance(exc, click.exceptions.Exit):
            sys.exit(exc.exit_code)
        raise


if __name__ == "__main__":
    main()
