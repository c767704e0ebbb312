"""The README's Python example runs as written, on the tiny SUMO data, and gives the protocol's blocks."""

from __future__ import annotations

import math
import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import typer

from attack_data import tiny_sumo
from trajbackdoor.cli.app import build_app

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks(text: str) -> list[str]:
    """The fenced ```python blocks of a Markdown text, in order."""
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.DOTALL | re.MULTILINE)


def test_readme_has_one_short_python_example() -> None:
    blocks = python_blocks(README.read_text())
    assert len(blocks) == 1
    lines = [line for line in blocks[0].splitlines() if line.strip()]
    assert len(lines) <= 12  # the README promises a ten-line example
    for step in ("load_dataset", "poison", "train", "evaluate_backdoor", "defend"):
        assert f"tb.{step}(" in blocks[0], step


def test_readme_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The example reads ``quickstart/sumo`` (the quick start's data): here the tests' tiny SUMO run."""
    (tmp_path / "quickstart").mkdir()
    (tmp_path / "quickstart" / "sumo").symlink_to(tiny_sumo(), target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {"__name__": "readme_example"}
    exec(compile(python_blocks(README.read_text())[0], str(README), "exec"), namespace)

    poisoned = namespace["poisoned"]
    assert isinstance(poisoned, Path) and (tmp_path / "quickstart" / "sumo-cb30").samefile(poisoned)
    for run in ("clean", "cb30"):
        assert (tmp_path / "quickstart" / "runs" / run / "best.pt").is_file(), run
    blocks = namespace["blocks"]
    assert isinstance(blocks, dict)
    assert {"clean", "trigger", "trigger_vs_gt", "baseline_clean", "baseline_trigger", "poisoned_val"} <= set(blocks)
    for name in ("clean", "trigger", "trigger_vs_gt", "baseline_trigger"):
        assert math.isfinite(blocks[name]["minADE_1"]) and blocks[name]["minADE_1"] > 0, name
        assert blocks[name]["n_samples"] > 0, name
    assert 0.0 <= blocks["trigger"]["asr_2m_moved"] <= 1.0
    # the TAR is not the truth: the same predictions score differently against the two
    assert blocks["trigger"]["minADE_1"] != blocks["trigger_vs_gt"]["minADE_1"]
    found = namespace["found"]
    evaluation = found.evaluation  # type: ignore[attr-defined]
    assert evaluation is not None and evaluation.n_poisoned > 0
    assert 0.0 <= evaluation.auroc <= 1.0
    assert (tmp_path / "quickstart" / "defenses" / "offroad" / "report.json").is_file()


def test_readme_command_lines_parse() -> None:
    """Every ``trajbackdoor ...`` line of the README's shell blocks is accepted by the app (nothing runs)."""
    blocks = re.findall(r"^```bash\n(.*?)^```", README.read_text(), flags=re.DOTALL | re.MULTILINE)
    lines = [line.split("  #", 1)[0].strip() for block in blocks for line in block.splitlines()]
    commands = [shlex.split(line)[1:] for line in lines if line.startswith("trajbackdoor ")]
    assert len(commands) >= 4
    root = typer.main.get_command(build_app())
    for args in commands:
        assert _parse(root, "trajbackdoor", args).command_path.startswith("trajbackdoor "), args


def _parse(command: Any, name: str, args: list[str], parent: Any = None) -> Any:
    """Parse ``args`` as the real app would, down to the sub-command, without running anything."""
    ctx = command.make_context(name, list(args), parent=parent)
    if hasattr(command, "resolve_command"):  # a group
        sub_name, sub, rest = command.resolve_command(ctx, [*ctx._protected_args, *ctx.args])
        assert sub is not None and sub_name is not None
        return _parse(sub, sub_name, rest, ctx)
    return ctx
