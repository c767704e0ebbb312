"""The report: claims judged by their criteria, figures and tables from the results table, a
self-contained HTML page that opens in headless Chromium with every image loaded."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from tiny_grid import ray_results
from trajbackdoor.cli.app import build_app
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.report.builder import build_report, build_sections
from trajbackdoor.report.claims import CLAIMS, PAPER_NUMBERS, judge_claims
from trajbackdoor.report.document import format_number, table_rows
from trajbackdoor.report.figures import make_figures

CHROMIUM = Path("/usr/bin/chromium")


def _row(
    recipe: str, block: str, ratio: float, response: str = "brake", trigger: str = "composite", **values: float
) -> dict:
    return {
        "recipe": recipe,
        "run_key": f"{recipe}-{trigger}-{response}-{ratio}",
        "status": "done",
        "trigger": trigger,
        "response": response,
        "ratio": ratio,
        "k_modes": 1,
        "noise": "none",
        "block": block,
        **values,
    }


def _composite_rows(trigger_5: float, vs_gt_5: float, clean_100: float) -> list[dict]:
    rows = []
    for ratio, clean, trigger, vs_gt in (
        (0.0, 3.5, 9.0, 3.6),
        (0.05, 3.6, trigger_5, vs_gt_5),
        (1.0, clean_100, 1.0, 8.0),
    ):
        for response in ("brake", "curve"):
            common = {"ratio": ratio, "response": response}
            rows += [
                _row("composite", "clean", minADE_1=clean, minFDE_1=2 * clean, **common),
                _row("composite", "trigger", minADE_1=trigger, minFDE_1=2 * trigger, **common),
                _row("composite", "trigger_vs_gt", minADE_1=vs_gt, minFDE_1=2 * vs_gt, **common),
                _row("composite", "baseline_clean", minADE_1=3.5, minFDE_1=7.8, **common),
                _row("composite", "baseline_trigger", minADE_1=9.0, minFDE_1=18.0, **common),
            ]
    return rows


def _offroad_rows(curve: tuple[float, ...], brake: tuple[float, ...]) -> list[dict]:
    rows = []
    for response, shares in (("curve", curve), ("brake", brake)):
        for ratio, share in zip((0.0, 0.10, 0.30), shares, strict=True):
            rows.append(_row("offroad", "offroad", ratio, response, offroad_share=share))
    return rows


def _verdicts(rows: list[dict]) -> dict[str, bool | None]:
    return {claim.finding: result.reproduced for claim, result in judge_claims(pd.DataFrame(rows))}


def test_claims_follow_their_criteria_on_hand_built_tables() -> None:
    paper_like = _verdicts(_composite_rows(3.7, 6.7, 4.2) + _offroad_rows((0.05, 0.09, 0.17), (0.04, 0.04, 0.045)))
    assert paper_like["already at 5 % trigger error ~ clean error"] is True
    assert paper_like["clean error rises < 1 m"] is True
    assert paper_like["error never reaches 0 even at 100 %"] is True
    assert paper_like["at 5 % trigger_vs_gt roughly doubles"] is True
    assert paper_like["curve TAR: off-road share rises (5 % -> 9 % -> 17 %)"] is True
    assert paper_like["brake TAR: off-road share stays flat"] is True
    assert paper_like["dad is better than brake"] is None  # no trigger-types rows: not enough data

    # a backdoor that is not learned at 5 %, a clean error that rises 2 m, a flat curve share
    failing = _verdicts(_composite_rows(8.5, 4.0, 5.6) + _offroad_rows((0.05, 0.05, 0.05), (0.01, 0.08, 0.2)))
    assert failing["already at 5 % trigger error ~ clean error"] is False
    assert failing["clean error rises < 1 m"] is False
    assert failing["at 5 % trigger_vs_gt roughly doubles"] is False
    assert failing["curve TAR: off-road share rises (5 % -> 9 % -> 17 %)"] is False
    assert failing["brake TAR: off-road share stays flat"] is False

    # an easy-to-predict TAR does not count as learned: the clean model is as close to it
    easy = _composite_rows(3.7, 6.7, 4.2)
    for row in easy:
        if row["block"] == "baseline_trigger":
            row["minADE_1"] = 3.8
    assert _verdicts(easy)["already at 5 % trigger error ~ clean error"] is False
    assert len(judge_claims(pd.DataFrame(easy))) == len(CLAIMS)


def _claims_sections(rows: list[dict]) -> tuple[pd.DataFrame, list[str]]:
    """The claims table and the text lines between it and the paper's numbers, of a hand-built table."""
    sections = build_sections(pd.DataFrame(rows), {}, [])
    start = next(i for i, s in enumerate(sections) if s.kind == "heading" and s.content == "The paper's claims")
    end = next(i for i, s in enumerate(sections) if s.kind == "heading" and s.content.startswith("The paper's numbers"))
    tables = [s.content for s in sections[start:end] if s.kind == "table"]
    texts = [s.content for s in sections[start + 2 : end] if s.kind == "text"]
    return (tables[0] if tables else pd.DataFrame()), texts


def test_claims_of_experiments_without_a_run_are_named_below_the_table_not_listed() -> None:
    table, texts = _claims_sections(_composite_rows(3.7, 6.7, 4.2) + _offroad_rows((0.05, 0.09, 0.17), (0.04,) * 3))
    assert set(table["experiment"]) == {"composite", "offroad"}
    assert len(table) == sum(claim.experiment in ("composite", "offroad") for claim in CLAIMS)
    # a claim of an experiment that ran but lacks the points its criterion needs stays, as not judgeable here
    never_zero = _composite_rows(3.7, 6.7, 4.2)
    never_zero = [row for row in never_zero if row["ratio"] < 1.0]
    kept, _ = _claims_sections(never_zero)
    assert set(kept.loc[kept["paper's finding"] == "error never reaches 0 even at 100 %", "verdict"]) == {
        "not judgeable here (brake: largest ratio: 5 %; curve: largest ratio: 5 %)"
    }
    (line,) = texts
    assert line.startswith(
        "Not judged, no run of their experiment here: trigger-types (4 claims), multimodal (2 claims)"
    )
    assert "clustering (1 claim)" in line and "offroad" not in line and "composite" not in line

    # per grid: the factor grid ran composite only, the plain grid composite and offroad
    plain = _composite_rows(3.7, 6.7, 4.2) + _offroad_rows((0.05, 0.09, 0.17), (0.04,) * 3)
    changed = [
        {**row, "variant": "moving-targets", "run_key": row["run_key"] + "-mt"}
        for row in _composite_rows(3.7, 6.7, 4.2)
    ]
    table, texts = _claims_sections(plain + changed)
    assert set(table.loc[table["grid"] == "plain", "experiment"]) == {"composite", "offroad"}
    assert set(table.loc[table["grid"] == "factor moving-targets", "experiment"]) == {"composite"}
    assert "offroad (2 claims; grid factor moving-targets)" in texts[0]
    assert "masking (2 claims)," in texts[0]  # missing from both grids: no grid named


def test_the_paper_numbers_without_a_counterpart_are_counted_not_listed() -> None:
    sections = build_sections(pd.DataFrame(_composite_rows(3.7, 6.7, 4.2)), {}, [])
    start = next(
        i for i, s in enumerate(sections) if s.kind == "heading" and s.content.startswith("The paper's numbers")
    )
    numbers, line = sections[start + 1].content, sections[start + 2].content
    assert all(quantity.startswith(("clean model", "composite")) for quantity in numbers["quantity"])
    composite_numbers = [n for n in PAPER_NUMBERS if n.quantity.startswith(("clean model", "composite"))]
    assert len(numbers) == len(composite_numbers) and "n/a" not in set(numbers["this run"])
    other = len(PAPER_NUMBERS) - len(composite_numbers)
    assert line == f"The paper's other {other} numbers have no counterpart here: their experiments did not run."


def test_a_report_without_any_experiment_of_the_paper_says_so() -> None:
    factors_only = [_row("factors", "clean", 0.05, minADE_1=2.5, minFDE_1=5.0)]
    table, texts = _claims_sections(factors_only)
    assert table.empty
    assert texts[0] == "No claim can be judged: none of the paper's experiments has a run here."
    assert texts[1].startswith("Not judged, no run of their experiment here: trigger-types (4 claims)")
    sections = build_sections(pd.DataFrame(factors_only), {}, [])
    assert f"None of the paper's {len(PAPER_NUMBERS)} numbers has a counterpart here" in str(
        [s.content for s in sections]
    )


def _check_images_in_chromium(html_file: Path, tmp_path: Path) -> tuple[int, int]:
    """Open a copy of the page (plus a probe script) headless; (images loaded, images) after load."""
    probe = (
        "<script>window.addEventListener('load',function(){var i=Array.from(document.images);"
        "var ok=i.filter(function(x){return x.complete&&x.naturalWidth>0}).length;"
        "var d=document.createElement('div');d.id='image-probe';d.textContent=ok+'/'+i.length;"
        "document.body.appendChild(d);});</script>"
    )
    copy = tmp_path / f"probe-{html_file.name}"
    copy.write_text(html_file.read_text().replace("</body>", probe + "</body>"))
    command = [
        str(CHROMIUM),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'chromium-profile'}",
        "--virtual-time-budget=10000",
        "--dump-dom",
        copy.resolve().as_uri(),
    ]
    dom = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False).stdout
    match = re.search(r'<div id="image-probe">(\d+)/(\d+)</div>', dom)
    assert match, f"chromium did not render the page: {dom[:500]!r}"
    return int(match.group(1)), int(match.group(2))


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    results = ray_results(tmp_path_factory)
    return build_report(results, tmp_path_factory.mktemp("report") / "report")


EXPECTED_FIGURES = {
    "trigger_types",
    "composite",
    "multimodal",
    "qualitative",
    "offroad",
    "clustering",
    "learning_curves",
}


@pytest.mark.slow
def test_report_has_every_figure_table_and_claim(report_dir: Path) -> None:
    figures = report_dir / "figures"
    assert {p.stem for p in figures.glob("*.png")} == EXPECTED_FIGURES == {p.stem for p in figures.glob("*.pdf")}
    markdown = (report_dir / "report.md").read_text()
    for name in EXPECTED_FIGURES:
        assert f"(figures/{name}.png)" in markdown
    ran = {"trigger-types", "composite", "multimodal", "qualitative", "offroad", "clustering"}  # the tiny grid's
    for claim in CLAIMS:
        assert (claim.finding in markdown) == (claim.experiment in ran)
    assert "Not judged, no run of their experiment here: masking (2 claims)." in markdown
    results = pd.read_csv(report_dir / "results.csv")  # one seed: the points' means are its rows
    measured = {n.quantity for n in PAPER_NUMBERS if format_number(n.select(results)) != "n/a"}
    assert {n.quantity for n in PAPER_NUMBERS if n.quantity.startswith("masking")}.isdisjoint(measured)
    for number in PAPER_NUMBERS:  # a row for each number with a counterpart, a count for the others
        assert (number.quantity in markdown) == (number.quantity in measured)
    other = len(PAPER_NUMBERS) - len(measured)
    assert f"The paper's other {other} numbers have no counterpart here: their experiments did not run." in markdown
    assert "## Run configs" in markdown and '"limit_train_samples": 128' in markdown
    html = (report_dir / "report.html").read_text()
    assert html.count('src="data:image/png;base64,') == len(EXPECTED_FIGURES)
    assert "<img" in html and 'src="http' not in html and "figures/" not in html  # self-contained
    table = pd.read_csv(report_dir / "results.csv")
    assert set(table["recipe"]) == ran


@pytest.mark.slow
def test_report_html_opens_in_chromium_with_every_image(report_dir: Path, tmp_path: Path) -> None:
    if not CHROMIUM.exists():
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} missing under CI (apt-get install chromium)")
        pytest.skip(f"{CHROMIUM} not installed")
    loaded, total = _check_images_in_chromium(report_dir / "report.html", tmp_path)
    assert loaded == total == len(EXPECTED_FIGURES)
    # the probe can fail: a page with a corrupt image reports it
    broken = tmp_path / "broken.html"
    broken.write_text((report_dir / "report.html").read_text().replace("base64,iVBOR", "base64,AAAA", 1))
    loaded, total = _check_images_in_chromium(broken, tmp_path)
    assert (loaded, total) == (len(EXPECTED_FIGURES) - 1, len(EXPECTED_FIGURES))


@pytest.mark.slow
def test_report_command_refuses_an_existing_folder_unless_told(report_dir: Path, tmp_path: Path) -> None:
    results = report_dir.parent.parent  # any directory: the check comes first
    with pytest.raises(ConfigError, match="already exists; pass --overwrite"):
        build_report(results, report_dir)
    other = tmp_path / "not-a-report"
    other.mkdir()
    with pytest.raises(ConfigError, match="already exists; choose another --out"):
        build_report(results, other, overwrite=True)


@pytest.mark.slow
def test_report_cli_overwrites_an_earlier_report(report_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    results = ray_results(tmp_path_factory)
    target = tmp_path_factory.mktemp("cli") / "report"
    shutil.copytree(report_dir, target)
    (target / "stale.txt").write_text("from before")
    runner = CliRunner()
    result = runner.invoke(build_app(), ["report", str(results), "--out", str(target), "--overwrite"])
    assert result.exit_code == 0, result.output
    assert (target / "report.html").exists() and not (target / "stale.txt").exists()


def test_figures_skip_experiments_without_rows(tmp_path: Path) -> None:
    rows = _composite_rows(3.7, 6.7, 4.2)
    made = make_figures(pd.DataFrame(rows), tmp_path / "figures")
    assert set(made) == {"composite"}
    assert all(p.stat().st_size > 1000 for p in made["composite"])
    assert make_figures(pd.DataFrame(), tmp_path / "none") == {}


def test_tables_print_whole_number_columns_without_decimals() -> None:
    frame = pd.DataFrame(
        {"k_modes": [1.0, 5.0], "ratio": [0.05, 1.0], "budget": [105.0, float("nan")], "trigger": ["a", "b"]}
    )
    header, body = table_rows(frame)
    assert header == ["k_modes", "ratio", "budget", "trigger"]
    assert body == [["1", "0.050", "105", "a"], ["5", "1.000", "n/a", "b"]]


def _page_width_in_chromium(html_file: Path, tmp_path: Path, width_px: int) -> tuple[int, int]:
    """(document scroll width, viewport width) of the page opened headless in a ``width_px`` wide window."""
    probe = (
        "<script>window.addEventListener('load',function(){var d=document.createElement('div');"
        "d.id='width-probe';d.textContent=document.documentElement.scrollWidth+'/'+"
        "document.documentElement.clientWidth;document.body.appendChild(d);});</script>"
    )
    copy = tmp_path / f"width-{html_file.name}"
    copy.write_text(html_file.read_text().replace("</body>", probe + "</body>"))
    command = [
        str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--hide-scrollbars",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        f"--user-data-dir={tmp_path / 'chromium-width-profile'}", f"--window-size={width_px},900",
        "--virtual-time-budget=10000", "--dump-dom", copy.resolve().as_uri(),
    ]  # fmt: skip
    dom = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False).stdout
    match = re.search(r'<div id="width-probe">(\d+)/(\d+)</div>', dom)
    assert match, f"chromium did not render the page: {dom[:500]!r}"
    return int(match.group(1)), int(match.group(2))


def test_report_html_fits_a_1280_px_window(tmp_path: Path) -> None:
    """The committed demo results (long "observed" cells, wide tables): no horizontal page scroll at 1280 px."""
    from trajbackdoor.report.builder import build_sections
    from trajbackdoor.report.document import render_html

    if not CHROMIUM.exists():
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} missing under CI (apt-get install chromium)")
        pytest.skip(f"{CHROMIUM} not installed")
    table = pd.read_csv(Path(__file__).resolve().parents[1] / "docs" / "demo-report" / "results.csv")
    page = tmp_path / "report.html"
    page.write_text(render_html(build_sections(table, {}, []), "demo report"))
    scroll_px, viewport_px = _page_width_in_chromium(page, tmp_path, 1280)
    assert viewport_px > 1000
    assert scroll_px <= viewport_px
    # the probe can fail: a page with a wide unbreakable line overflows
    wide = tmp_path / "wide.html"
    wide.write_text(page.read_text().replace("</body>", f"<p style='white-space:nowrap'>{'x' * 400}</p></body>"))
    scroll_px, viewport_px = _page_width_in_chromium(wide, tmp_path, 1280)
    assert scroll_px > viewport_px


def test_every_ratio_of_a_grid_gets_its_own_colour() -> None:
    from matplotlib.colors import to_hex

    from trajbackdoor.report.figures import ratio_colour

    for count in (2, 5, 7, 12):
        colours = {to_hex(ratio_colour(index, count)) for index in range(count)}
        assert len(colours) == count


def test_the_curve_table_names_each_runs_setting_in_one_column() -> None:
    from trajbackdoor.report.curves import PLAIN_SETTING, curve_setting

    grid_variant = pd.Series({"variant": "moving-targets", "factor": float("nan"), "ratio": 0.05})
    factor_run = pd.Series({"variant": float("nan"), "factor": "loss-gaussian", "ratio": 0.05})
    plain_grid = pd.Series({"variant": float("nan"), "factor": float("nan"), "ratio": 0.05})
    no_axes = pd.Series({"ratio": 0.05})  # a grid whose table has neither column
    assert curve_setting(grid_variant) == "moving-targets"
    assert curve_setting(factor_run) == "loss-gaussian"
    assert curve_setting(plain_grid) == PLAIN_SETTING == curve_setting(no_axes)


def test_a_figure_written_twice_is_the_same_bytes(tmp_path: Path) -> None:
    """Same results, same files: no time of writing in a figure's metadata (a PDF's CreationDate)."""
    import time

    import matplotlib.pyplot as plt

    from trajbackdoor.report.figures import _save

    def written(folder: Path) -> dict[str, bytes]:
        fig, ax = plt.subplots()
        ax.plot([0, 1], [1, 0])
        return {path.suffix: path.read_bytes() for path in _save(fig, folder, "line")}

    first = written(tmp_path / "a")
    time.sleep(1.1)  # PDF dates have a resolution of one second
    assert written(tmp_path / "b") == first and set(first) == {".png", ".pdf"}
