"""An option that a protocol or a defense does not use is one line and status 2, not silently ignored (issue 28)."""

from __future__ import annotations

from pathlib import Path

import pytest

from trajbackdoor.cli.app import main


def _status(args: list[str]) -> int:
    try:
        main(args)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


@pytest.mark.parametrize(
    ("protocol", "option", "said"),
    [
        ("backdoor", ["--split", "val"], "--split: does not apply to --protocol backdoor (it scores the test split)"),
        ("sensitivity", ["--split", "train"], "--split: does not apply to --protocol sensitivity"),
        ("standard", ["--baseline-run", "CLEAN"], "--baseline-run: does not apply to --protocol standard"),
        ("standard", ["--trigger", "composite"], "--trigger: does not apply to --protocol standard"),
        ("learning-curve", ["--data", "DATA"], "--data: does not apply to --protocol learning-curve"),
        ("memorisation", ["--save-predictions"], "--save-predictions: does not apply to --protocol memorisation"),
    ],
)
def test_evaluate_refuses_an_option_its_protocol_ignores(
    protocol: str, option: list[str], said: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    code = _status(["evaluate", str(tmp_path / "run"), "--protocol", protocol, *option, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and said in " ".join(err.split()) and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("defense", ["counterfactual", "social-attention", "fine-pruning", "masking"])
def test_defend_refuses_split_for_a_defense_that_does_not_examine_one(
    defense: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    code = _status(["defend", defense, "--data", str(tmp_path / "data"), "--split", "train", "--out", str(out)])
    err = " ".join(capsys.readouterr().err.split())
    assert code == 2 and f"--split: does not apply to {defense!r}" in err
    assert not out.exists()
