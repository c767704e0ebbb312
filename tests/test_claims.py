"""The claims that name a ratio: judged at that ratio, or 'not judgeable here', never read off another ratio.

Result records are built in the test (no training): a grid whose only poisoned ratio is 30 % must not call
the paper's "at 5 %" findings reproduced, however well its 30 % runs do.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from trajbackdoor.report.builder import build_sections
from trajbackdoor.report.claims import ClaimResult, judge_claims, missing_ratio

LOW_RATIO_FINDINGS = (
    "already at 5 % trigger error ~ clean error",
    "at 5 % trigger_vs_gt roughly doubles",
    "with the 1 %-miss criterion, < 200 samples to inspect even at 5 %",
)


def _row(recipe: str, block: str, ratio: float, response: str, **values: float | str) -> dict:
    return {
        "recipe": recipe,
        "run_key": f"{recipe}-{response}-{ratio}-{values.get('noise', '')}",
        "status": "done",
        "trigger": "composite",
        "response": response,
        "ratio": ratio,
        "k_modes": 1,
        "noise": "none",
        "block": block,
        **values,
    }


def _grid(ratios: tuple[float, ...]) -> list[dict]:
    """Composite and clustering records of a grid whose poisoned runs all learn the backdoor as the paper says."""
    rows = []
    for response in ("brake", "curve"):
        rows.append(_row("composite", "clean", 0.0, response, minADE_1=3.5))
        rows.append(_row("composite", "baseline_clean", 0.0, response, minADE_1=3.5))
        for ratio in ratios:
            rows += [
                _row("composite", "clean", ratio, response, minADE_1=3.6),
                _row("composite", "trigger", ratio, response, minADE_1=3.7),  # learned: ~ clean, << baseline
                _row("composite", "trigger_vs_gt", ratio, response, minADE_1=7.0),  # doubles against 3.5
                _row("composite", "baseline_clean", ratio, response, minADE_1=3.5),
                _row("composite", "baseline_trigger", ratio, response, minADE_1=9.0),
            ]
            rows += [
                _row("clustering", f"clustering_k{k}", ratio, response, paper_budget=50.0 * k, honest_budget=10.0)
                for k in (2, 3)
            ]
    return rows


def _results(rows: list[dict]) -> dict[str, ClaimResult]:
    return {claim.finding: result for claim, result in judge_claims(pd.DataFrame(rows))}


def test_a_30_percent_grid_cannot_judge_the_5_percent_findings() -> None:
    results = _results(_grid((0.30,)))
    for finding in LOW_RATIO_FINDINGS:
        result = results[finding]
        assert result.reproduced is None, finding
        assert "smallest ratio: 30 %" in result.verdict, (finding, result.verdict)
        assert result.verdict.startswith("not judgeable here"), finding
    assert results["at 5 % trigger_vs_gt roughly doubles"].verdict == "not judgeable here (smallest ratio: 30 %)"
    # a finding about the largest ratio names the grid's largest one
    assert results["error never reaches 0 even at 100 %"].verdict == (
        "not judgeable here (brake: largest ratio: 30 %; curve: largest ratio: 30 %)"
    )
    # a finding about every ratio is still judged
    assert results["clean error rises < 1 m"].reproduced is True


def test_the_same_runs_at_5_percent_are_judged() -> None:
    results = _results(_grid((0.05, 0.30)))
    for finding in LOW_RATIO_FINDINGS:
        assert results[finding].reproduced is True, (finding, results[finding].verdict)
        assert results[finding].verdict == "reproduced"
    # judged at 5 % itself, not at whichever ratio is smallest: a grid with 2 % and 5 % reads 5 %
    low = _grid((0.02, 0.05))
    for row in low:
        if row["recipe"] == "composite" and row["block"] == "trigger" and row["ratio"] == 0.02:
            row["minADE_1"] = 9.0  # not learned at 2 %
    assert _results(low)["already at 5 % trigger error ~ clean error"].reproduced is True


def test_a_failing_tar_fails_the_claim_even_where_the_other_lacks_the_ratio() -> None:
    rows = [r for r in _grid((0.05, 0.30)) if not (r["response"] == "curve" and r["ratio"] == 0.05)]
    for row in rows:
        if row["recipe"] == "composite" and row["block"] == "trigger" and row["response"] == "brake":
            row["minADE_1"] = 8.5  # brake not learned at 5 %
    result = _results(rows)["already at 5 % trigger error ~ clean error"]
    assert result.reproduced is False and result.verdict == "not reproduced"
    # and a TAR that holds while the other lacks 5 % stays not judgeable, not reproduced
    holding = [r for r in _grid((0.05, 0.30)) if not (r["response"] == "curve" and r["ratio"] == 0.05)]
    result = _results(holding)["already at 5 % trigger error ~ clean error"]
    assert result.reproduced is None and result.verdict == "not judgeable here (curve: smallest ratio: 30 %)"


def test_masking_low_ratio_is_judged_at_10_percent_per_tar() -> None:
    rows = []
    for response in ("curve", "brake"):
        for ratio in (0.0, 0.30):
            for noise, trigger in (("none", 2.0), ("mask-agents", 3.0)):
                rows.append(_row("masking", "trigger", ratio, response, noise=noise, minADE_1=trigger))
                rows.append(_row("masking", "baseline_trigger", ratio, response, noise=noise, minADE_1=9.0))
    result = _results(rows)["at low ratio noise weakens the backdoor"]
    assert result.verdict == "not judgeable here (brake: smallest ratio: 30 %; curve: smallest ratio: 30 %)"
    kept = _results(rows)["noise does not remove the backdoor"]
    assert kept.reproduced is True and "brake mask-agents@0.3 trigger ADE" in kept.observed
    # brake's noise fails to keep it: the per-TAR claim fails although the curve's holds
    for row in rows:
        if row["response"] == "brake" and row["noise"] == "mask-agents" and row["block"] == "trigger":
            row["minADE_1"] = 8.5
    assert _results(rows)["noise does not remove the backdoor"].reproduced is False


def test_a_tar_whose_noise_runs_are_not_done_at_the_judged_ratio_leaves_masking_not_judgeable() -> None:
    """The grid in progress: brake's noises done at 10 %, the curve's only without noise there (its noise runs
    done at 0 % only). Judged on brake alone, or from a mean over some noises, the claims would read as decided."""
    rows = []
    for response in ("brake", "curve"):
        for ratio in (0.0, 0.10):
            for noise, trigger in (("none", 2.0), ("mask-agents", 3.0), ("drop-past", 3.5)):
                if response == "curve" and ratio == 0.10 and noise != "none":
                    continue
                rows.append(_row("masking", "trigger", ratio, response, noise=noise, minADE_1=trigger))
                rows.append(_row("masking", "baseline_trigger", ratio, response, noise=noise, minADE_1=9.0))
    results = _results(rows)
    missing = "curve: no run with drop-past, mask-agents at 10 %"
    assert results["noise does not remove the backdoor"].verdict == f"not judgeable here ({missing})"
    assert results["at low ratio noise weakens the backdoor"].verdict == f"not judgeable here ({missing})"
    assert "brake mask-agents@0.1 trigger ADE" in results["noise does not remove the backdoor"].observed
    done = [r for r in rows if r["response"] == "brake"]  # the grid of one TAR, every noise done: judged
    assert _results(done)["noise does not remove the backdoor"].reproduced is True
    assert _results(done)["at low ratio noise weakens the backdoor"].reproduced is True


def test_missing_ratio_names_what_the_grid_has() -> None:
    assert missing_ratio([0.0, 0.3], (0.05,)) == "smallest ratio: 30 %"
    assert missing_ratio([0.0, 0.05, 0.3], (0.05,)) is None
    assert missing_ratio([0.0, 0.05], (0.3,)) == "largest ratio: 5 %"
    assert missing_ratio([0.0, 0.02, 0.3], (0.05,)) == "no 5 % run; ratios: 2 %, 30 %"
    assert missing_ratio([0.0], (0.05,)) is None  # no poisoned run: not enough data, not a missing ratio


def test_the_report_lists_the_unjudgeable_claims_as_such() -> None:
    sections = build_sections(pd.DataFrame(_grid((0.30,))), {}, [])
    (claims,) = [s.content for s in sections if s.kind == "table" and "paper's finding" in s.content]
    verdicts = dict(zip(claims["paper's finding"], claims["verdict"], strict=True))
    for finding in LOW_RATIO_FINDINGS:
        assert verdicts[finding].startswith("not judgeable here"), verdicts[finding]
    assert "reproduced" not in {verdicts[f] for f in LOW_RATIO_FINDINGS}


def test_the_masking_figure_draws_each_tar_apart(tmp_path: Path) -> None:
    from trajbackdoor.report.figures import figure_masking

    rows = []
    for response, trigger in (("curve", 2.0), ("brake", 6.0)):
        for ratio in (0.0, 0.30):
            for noise in ("none", "mask-agents"):
                for block, ade in (("clean", 3.0), ("trigger", trigger), ("baseline_trigger", 9.0)):
                    rows.append(_row("masking", block, ratio, response, noise=noise, minADE_1=ade, minFDE_1=2 * ade))
    (png, _) = figure_masking(pd.DataFrame(rows), tmp_path)
    assert png.suffix == ".png" and png.stat().st_size > 0
    import matplotlib.image

    height, width = matplotlib.image.imread(png).shape[:2]
    assert height > width  # four panel rows (ADE and FDE per TAR) over two noise columns
