"""The ``trajbackdoor`` command line: a thin typer app over the library.

Each module of :mod:`trajbackdoor.cli` but this one defines ``register(app: CliApp)`` and adds its commands
there, so adding a command touches one file. Errors the project raises on purpose
(:class:`~trajbackdoor.core.errors.TrajBackdoorError`) print one line and exit with status 2; ``--debug``
shows the traceback.
"""

from __future__ import annotations

import importlib
import pkgutil
import signal
import sys
from dataclasses import dataclass, field
from typing import NoReturn

import typer
from rich.console import Console
from rich.markup import escape

from trajbackdoor import cli
from trajbackdoor.core import processes
from trajbackdoor.core.errors import TrajBackdoorError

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
        help="Backdoor attacks on trajectory prediction, and defenses against them.\n\n"
        "Exit status: 0 done, 1 a failed experiment run, 2 bad input or usage (one line; add --debug anywhere "
        "on the command line for the traceback), 130 interrupted (Ctrl-C), 143 terminated (SIGTERM).",
        no_args_is_help=True,
        pretty_exceptions_enable=False,
        add_completion=False,
    )
    app = CliApp(root)
    for info in sorted(pkgutil.iter_modules(cli.__path__), key=lambda i: i.name):
        if info.name != "app":
            importlib.import_module(f"{cli.__name__}.{info.name}").register(app)
    app.finalise()
    return root


def main(argv: list[str] | None = None) -> None:
    """Entry point: run the app and exit with a status a script can test.

    0: done; 1: a command that ran but failed (``experiment run`` with a failed run); 2: bad input
    (a project error or a usage error, printed as one line); 130: interrupted (Ctrl-C); 143: terminated
    (SIGTERM). On either signal every process the command started is stopped too.
    ``--debug`` (anywhere on the line) shows the traceback of a project error instead.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    if debug:
        args.remove("--debug")
    processes.install_stop_handlers()  # Ctrl-C and SIGTERM stop the workers too (core/processes.py)
    _help_width()
    try:
        # standalone_mode=False hands back the status typer would exit with (typer.Exit, Ctrl-C -> 130)
        code = build_app()(args, standalone_mode=False)
    except TrajBackdoorError as exc:
        if processes.received is not None:  # an error on the way out of an interrupted command
            _interrupted()
        if debug:
            raise
        console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:  # outside the command (typer turns one inside into status 130)
        code = 130
    except typer.Abort:
        code = 130
    except typer.TyperException as exc:  # click's usage errors (unknown command or option, bad value)
        _usage_error(exc)
    except Exception:
        if processes.received is not None:  # e.g. a pool whose workers were stopped
            _interrupted()
        raise
    if code == 130 or processes.received is not None:
        _interrupted()
    if isinstance(code, int) and code != 0:
        sys.exit(code)


#: the width of ``--help`` when the output is not a terminal (rich's 80 columns squeezed option help into
#: 20-character columns); a terminal's own width, or TERMINAL_WIDTH, wins
HELP_WIDTH = 120


def _help_width() -> None:
    import typer.rich_utils

    from trajbackdoor.core.console import wide_layout

    if typer.rich_utils.MAX_WIDTH is None and wide_layout():
        typer.rich_utils.MAX_WIDTH = HELP_WIDTH


def _interrupted() -> NoReturn:
    """Stop what the command started, say so, and exit 130 (Ctrl-C) or 143 (SIGTERM)."""
    processes.stop_tree()
    if processes.received == signal.SIGTERM:
        console.print("terminated")
        sys.exit(128 + signal.SIGTERM)
    console.print("interrupted")
    sys.exit(130)


def _usage_error(exc: typer.TyperException) -> NoReturn:
    """One line naming the command and what was wrong with its arguments, then exit status 2.

    A group called without a sub-command prints its help instead (click's ``no_args_is_help``).
    """
    from typer._click.exceptions import NoArgsIsHelpError

    if isinstance(exc, NoArgsIsHelpError):
        typer.echo(exc.format_message())
        sys.exit(2)
    ctx = getattr(exc, "ctx", None)
    where = f"{ctx.command_path}: " if ctx is not None else ""
    hint = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
    message = " ".join(exc.format_message().split())
    console.print(f"[bold red]error:[/] {escape(where + message + hint)}", highlight=False, soft_wrap=True)
    sys.exit(int(getattr(exc, "exit_code", 2)) or 2)


if __name__ == "__main__":
    main()
