"""The fidelity table: one row per finding of the paper, judged on a seeded grid (per seed too) beside a reference.

Result records are built in the test (no training): a long-like grid (plain and moving-targets parts, seeds
0-2 at 5 %, one seed for the clean model and 30 %) and a demo-like reference whose only ratio is 30 %.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.report.builder import build_sections
from trajbackdoor.report.claims import CLAIMS
from trajbackdoor.report.fidelity import (
    HEADING,
    fidelity_table,
    insert_fidelity_table,
    load_reference,
    reference_label,
    seed_tables,
)


def _row(ratio: float, response: str, block: str, seed: int, variant: str | None, ade: float) -> dict:
    return {
        "recipe": "composite",
        "run_key": f"{variant}-{response}-{ratio}-{seed}",
        "status": "done",
        "trigger": "composite",
        "response": response,
        "ratio": ratio,
        "seed": seed,
        "variant": variant,
        "k_modes": 1,
        "block": block,
        "minADE_1": ade,
    }


def _point(ratio: float, response: str, seed: int, variant: str | None, trigger: float, vs_gt: float) -> list[dict]:
    return [
        _row(ratio, response, "clean", seed, variant, 3.0),
        _row(ratio, response, "trigger", seed, variant, trigger),
        _row(ratio, response, "trigger_vs_gt", seed, variant, vs_gt),
        _row(ratio, response, "baseline_clean", seed, variant, 3.0),
        _row(ratio, response, "baseline_trigger", seed, variant, 9.0),
    ]


def _long_grid() -> list[dict]:
    """Moving targets: brake at 5 % learned by seeds 0 and 2 (2.0 m), not by seed 1 (8.5 m); the curve by all;
    the plain part learns nothing at 5 %."""
    rows = []
    for variant, brake_5 in ((None, (8.5, 8.5, 8.5)), ("moving-targets", (2.0, 8.5, 2.0))):
        for response in ("brake", "curve"):
            rows += _point(0.0, response, 0, variant, 9.0, 3.0)  # the clean model: one seed
            rows += _point(0.30, response, 0, variant, 1.0, 8.0)  # 30 %: one seed
            for seed in (0, 1, 2):
                trigger = brake_5[seed] if response == "brake" else 2.5
                rows += _point(0.05, response, seed, variant, trigger, 7.0 if trigger < 3 else 3.1)
    return rows


def _demo_grid() -> pd.DataFrame:
    rows = []
    for response in ("brake", "curve"):
        rows += _point(0.0, response, 0, None, 9.0, 3.0)
        rows += _point(0.30, response, 0, None, 1.0, 8.0)
    return pd.DataFrame(rows).drop(columns=["variant", "seed"])


def test_seed_tables_keep_the_points_run_once_for_every_seed() -> None:
    table = pd.DataFrame(_long_grid())
    per_seed = seed_tables(table)
    assert sorted(per_seed) == [0, 1, 2]
    for seed, rows in per_seed.items():
        five = rows[rows["ratio"] == 0.05]
        assert set(five["seed"]) == {seed}
        assert len(rows[rows["ratio"] == 0.0]) == len(table[table["ratio"] == 0.0])  # the clean model in each
        assert len(rows[rows["ratio"] == 0.30]) == len(table[table["ratio"] == 0.30])
    assert seed_tables(table[table["seed"] == 0]) == {}  # one seed: nothing to spread
    assert seed_tables(table, "masking") == {}  # no seeded point of that experiment
    assert sorted(seed_tables(table, "composite")) == [0, 1, 2]


def test_a_finding_of_an_experiment_run_with_one_seed_has_one_seed_beside_a_seeded_grid() -> None:
    masking = []
    for noise, trigger in (("none", 2.0), ("mask-agents", 2.4)):  # seed 0 only, beside composite's seeds 0-2
        for row in _point(0.10, "brake", 0, "moving-targets", trigger, 7.0):
            masking.append({**row, "recipe": "masking", "noise": noise, "run_key": f"m-{noise}-{row['block']}"})
    frame = fidelity_table(pd.DataFrame(_long_grid() + masking)).set_index("paper's finding")
    weakens = frame.loc["at low ratio noise weakens the backdoor"]
    assert weakens["long: verdict (seed mean)"] == "reproduced"  # 2.4 m with noise > 2.0 m without
    assert weakens["seeds"] == "one seed"  # was "3 of 3 reproduced": composite's seeds, the same masking rows


def test_fidelity_table_judges_every_finding_on_the_realistic_attack_beside_the_reference() -> None:
    frame = fidelity_table(pd.DataFrame(_long_grid()), {"demo-report": _demo_grid()})
    assert len(frame) == len(CLAIMS) == 16
    assert list(frame["paper's finding"]) == [claim.finding for claim in CLAIMS]
    rows = frame.set_index("paper's finding")

    low = rows.loc["already at 5 % trigger error ~ clean error"]
    assert low["long grid"] == "factor moving-targets"  # the variant part, not the plain one
    assert low["long: verdict (seed mean)"] == "not reproduced"  # mean brake 4.17 m > 1.25 x 3.0 m
    assert low["seeds"] == "2 of 3 reproduced (seed 0: reproduced, seed 1: not reproduced, seed 2: reproduced)"
    assert "brake@0.05 trigger ADE = 4.17 (2.00-8.50)" in low["observed (mean; min-max over seeds)"]
    assert "curve@0.05 trigger ADE = 2.50;" in low["observed (mean; min-max over seeds)"]  # equal seeds: no range
    # the reference's only ratio is 30 %: its 5 % findings are not judgeable, never reproduced
    both = "brake: smallest ratio: 30 %; curve: smallest ratio: 30 %"
    assert low["demo-report: verdict"] == f"not judgeable here ({both})"
    doubles = rows.loc["at 5 % trigger_vs_gt roughly doubles"]
    assert doubles["demo-report: verdict"] == "not judgeable here (smallest ratio: 30 %)"

    rise = rows.loc["clean error rises < 1 m"]
    assert rise["long: verdict (seed mean)"] == "reproduced" and rise["seeds"] == "3 of 3 reproduced"
    never_zero = rows.loc["error never reaches 0 even at 100 %"]
    assert never_zero["long: verdict (seed mean)"].startswith("not judgeable here") and never_zero["seeds"] == (
        "3 of 3 agree"
    )
    masking = rows.loc["noise does not remove the backdoor"]
    assert masking["long: verdict (seed mean)"] == "not run at this scale" and masking["long grid"] == ""
    assert masking["demo-report: verdict"] == "not run"


def test_fidelity_table_falls_back_to_the_plain_part_and_sits_before_the_paper_numbers() -> None:
    plain_only = [r for r in _long_grid() if r["variant"] is None]
    for row in plain_only:
        row.pop("variant")
    frame = fidelity_table(pd.DataFrame(plain_only))
    low = frame.set_index("paper's finding").loc["already at 5 % trigger error ~ clean error"]
    assert low["long grid"] == "plain" and low["seeds"] == "3 of 3 not reproduced"
    assert not [c for c in frame.columns if c.endswith(": verdict") and not c.startswith("long")]

    sections = insert_fidelity_table(build_sections(pd.DataFrame(plain_only), {}, []), pd.DataFrame(plain_only), {})
    headings = [s.content for s in sections if s.kind == "heading"]
    at = headings.index(HEADING)
    assert headings[at - 1] == "The paper's claims" and headings[at + 1].startswith("The paper's numbers")


def test_a_reference_must_be_a_results_table(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"no results\.csv"):
        load_reference(tmp_path)
    (tmp_path / "results.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ConfigError, match="not a results table"):
        load_reference(tmp_path / "results.csv")
    _demo_grid().to_csv(tmp_path / "results.csv", index=False)
    assert len(load_reference(tmp_path)) == len(_demo_grid())
    assert reference_label(tmp_path / "results.csv") == tmp_path.name == reference_label(tmp_path)
