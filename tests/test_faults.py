"""Issue 28: the inputs and situations where a result could silently be wrong or a process misbehaved.

One test per defect; through the CLI in a subprocess where the defect is in the CLI, with real signals
to real processes and real processes racing for a lock. The fault matrix is docs/fault-matrix.md.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from trajbackdoor.core.errors import DataError
from trajbackdoor.data.dataset import FINGERPRINT_FIELD, Dataset, load_dataset, write_overlay

# ------------------------------------------------------------------------------ the base of an overlay


def _overlay(base: Dataset, path: Path) -> Path:
    rows = np.array([0, 3])
    values = np.asarray(base.arrays["fut_xy"][rows]) + 1.0
    return write_overlay(base, path, rows, {"fut_xy": values}, pd.DataFrame({"row": rows}), {"attack": "test"})


def _reordered_copy(base: Dataset, path: Path) -> Path:
    """The same samples as ``base`` in another row order (same count, same shapes)."""
    shutil.copytree(base.path, path)
    order = np.roll(np.arange(len(base)), 1)
    base.meta.iloc[order].reset_index(drop=True).to_parquet(path / "meta.parquet", index=False)
    for name in base.specs:
        np.save(path / "arrays" / f"{name}.npy", np.asarray(base.arrays[name])[order])
    return path


def _set_base(overlay: Path, base: Path, drop_fingerprint: bool = False) -> None:
    info = json.loads((overlay / "dataset.json").read_text())
    info["base"] = str(base)
    if drop_fingerprint:
        info.pop(FINGERPRINT_FIELD)
    (overlay / "dataset.json").write_text(json.dumps(info))


def test_overlay_refuses_a_reordered_base_naming_both(sumo: Dataset, tmp_path: Path) -> None:
    overlay = _overlay(sumo, tmp_path / "poisoned")
    assert load_dataset(overlay).info[FINGERPRINT_FIELD] == sumo.fingerprint
    other = _reordered_copy(sumo, tmp_path / "reordered")
    _set_base(overlay, other)
    with pytest.raises(DataError) as refused:
        load_dataset(overlay)
    message = str(refused.value)
    assert str(overlay) in message and str(other) in message and "sample ids" in message
    assert sumo.fingerprint["sample_ids_sha256"] in message
    assert load_dataset(other).fingerprint["sample_ids_sha256"] in message


def test_overlay_without_fingerprint_still_loads(sumo: Dataset, tmp_path: Path) -> None:
    """An overlay written before fingerprints: only the sample count is checked, as before."""
    overlay = _overlay(sumo, tmp_path / "poisoned")
    _set_base(overlay, sumo.path, drop_fingerprint=True)
    loaded = load_dataset(overlay)
    np.testing.assert_array_equal(loaded.arrays["fut_xy"][3], np.asarray(sumo.arrays["fut_xy"][3]) + 1.0)


def test_overlay_whose_base_is_itself_is_one_line(sumo: Dataset, tmp_path: Path) -> None:
    overlay = _overlay(sumo, tmp_path / "poisoned")
    _set_base(overlay, overlay)
    with pytest.raises(DataError, match="loop of overlays"):
        load_dataset(overlay)


# ------------------------------------------------------------------------------ parameter ranges


def test_every_default_lies_in_its_range_and_the_ranges_refuse_outside() -> None:
    from dataclasses import MISSING, fields

    from trajbackdoor.attack.ranges import RANGES
    from trajbackdoor.attack.responses import RESPONSES, make_response
    from trajbackdoor.attack.triggers import TRIGGERS, make_trigger
    from trajbackdoor.core.errors import ConfigError

    for kind, registry in (("trigger", TRIGGERS), ("response", RESPONSES)):
        for name, cls in registry.items():
            for f in fields(cls):
                if f.default is MISSING or isinstance(f.default, bool) or not isinstance(f.default, int | float):
                    continue
                low, high = RANGES[kind][f.name]  # every numeric parameter has a range
                assert low <= f.default <= high, (kind, name, f.name)
    with pytest.raises(ConfigError, match=r"'distance_m' = 1000000000.0 is outside its range \[0.5, 60\]"):
        make_trigger("spatial-front", {"distance_m": 1e9})
    with pytest.raises(ConfigError, match="'lateral_accel_mps2'"):
        make_response("curve", {"lateral_accel_mps2": 50.0})
    assert make_trigger("spatial-front", {"distance_m": 12.0}).params()["distance_m"] == 12.0  # a recipe's value


# ------------------------------------------------------------------------------ report.md


def test_report_markdown_shows_raw_html_from_results_as_text() -> None:
    from trajbackdoor.report.document import Section, render_markdown

    frame = pd.DataFrame({"error": ['<script>alert("x")</script>', "ratio < 5 % & ok"], "<b>axis": [1.0, 2.5]})
    text = render_markdown(
        [Section("text", "failed: <img src=x onerror=alert(1)>"), Section("table", frame, caption="<i>c</i>")], "f"
    )
    assert "<script" not in text and "<img" not in text and "<b>" not in text and "<i>" not in text
    assert "&lt;script>" in text and "ratio < 5 % & ok" in text  # text that is no tag is unchanged


# ------------------------------------------------------------------------------ output that is not a terminal


def test_plain_progress_prints_a_line_every_tenth_and_on_a_new_description() -> None:
    import io

    from rich.console import Console

    from trajbackdoor.core.console import PlainProgress

    out = io.StringIO()
    progress = PlainProgress(Console(file=out, width=200))
    task = progress.add_task("simulate train", total=100)
    for _ in range(100):
        progress.advance(task)
    lines = out.getvalue().splitlines()
    assert len(lines) == 11  # 1 % (the first step), then 10 %, 20 %, ..., 100 %
    assert lines[1].startswith("simulate train: 10/100 (10 %)") and lines[-1].startswith("simulate train: 100/100")
    progress.update(task, description="train 1234abcd")  # the grid's next node: a line even within a tenth
    assert out.getvalue().splitlines()[-1].startswith("train 1234abcd: 100/100")


def test_show_value_is_for_people_not_a_repr() -> None:
    from pydantic_core import PydanticUndefined

    from trajbackdoor.core.console import show_value

    assert show_value({"off_road": 3, "short": 1}) == "off_road=3, short=1"
    assert show_value([0.0, 0.25]) == "[0, 0.25]" and show_value(1 / 3) == "0.3333"
    assert show_value(PydanticUndefined) == "required"


# ------------------------------------------------------------------------------ a run that travels


def test_a_run_records_its_training_attack_and_answers_without_its_data(sumo: Dataset, tmp_path: Path) -> None:
    from trajbackdoor.attack.poison import poison_dataset
    from trajbackdoor.attack.setting import recorded_setting
    from trajbackdoor.core.errors import ModelError
    from trajbackdoor.training.attack_record import ATTACK_FILE, read_training_data_record, training_attack_setting
    from trajbackdoor.training.config import TrainConfig
    from trajbackdoor.training.trainer import train

    tar = {"min_radius_m": 20.0}
    out = tmp_path / "poisoned"
    poisoned = load_dataset(poison_dataset(sumo, "spatial-front", "curve", 0.1, 0, out, None, None, tar))
    quick = {"epochs": 1, "modes": 1, "limit_train_samples": 16, "limit_val_samples": 8, "progress": False}
    run = train(TrainConfig(data=poisoned.path, out=tmp_path / "run", learning_curve_samples=0, **quick))
    expected, fingerprint = recorded_setting(poisoned), poisoned.fingerprint
    assert expected is not None
    shutil.move(poisoned.path, tmp_path / "moved")  # the run travels without its training data
    setting = training_attack_setting(run)
    assert setting is not None
    assert {**setting.as_dict(), "source": ""} == {**expected.as_dict(), "source": ""}
    assert setting.response_params["min_radius_m"] == 20.0
    record = read_training_data_record(run)
    assert record is not None and record["attack"]["ratio"] == 0.1
    assert record["dataset"]["fingerprint"] == fingerprint
    assert record["dataset"]["base_fingerprint"] == sumo.fingerprint

    clean_run = train(TrainConfig(data=sumo.path, out=tmp_path / "clean", model="constant-velocity", **quick))
    assert training_attack_setting(clean_run) is None
    (clean_run / ATTACK_FILE).unlink()  # a run from before the record: said so, not guessed
    with pytest.raises(ModelError, match=r"attack\.json: missing"):
        training_attack_setting(clean_run)
