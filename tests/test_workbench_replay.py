"""The workbench's closed-loop replay in a real headless Chromium (driven over the DevTools pipe).

Inputs are real: one short SUMO episode on the generated ``grid`` network (constant-velocity
predictor, trigger driven), one episode that SUMO fails (a route file naming a route that does not
exist, as in tests/test_closed_loop.py), and a copy of the first under an HTML-hostile folder and
predictor name, in a grid folder as ``trajbackdoor closed-loop`` lays it out.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("libsumo")

from trajbackdoor.cli.app import main
from trajbackdoor.closed_loop.episode import Environment, EpisodeConfig, run_episode
from trajbackdoor.closed_loop.predictors import constant_velocity
from trajbackdoor.closed_loop.runner import Cell, write_episode
from trajbackdoor.core.io import write_json
from trajbackdoor.data.dataset import SampleConfig
from trajbackdoor.workbench.browser import Browser
from trajbackdoor.workbench.episodes import load_replay

#: the shortest episode with a few planning steps: planning starts 2 s after the insertion
SHORT = EpisodeConfig(warmup_s=30.0, duration_s=6.0, n_demands=1)
HOSTILE = '<img src=x onerror="window.__pwned=1">'
DONE = "constant-velocity-on-00002"
FAILED = "constant-velocity-off-00005"
HOSTILE_EPISODE = f"{HOSTILE}-00009"


def _cli(args: list[object]) -> None:
    main([str(a) for a in args])


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A grid folder: one done episode, one failed one, and the done one under a hostile name."""
    root = tmp_path_factory.mktemp("replay")
    env = Environment.for_network("grid", root / "env")
    out = root / "grid"
    (out / "episodes").mkdir(parents=True)
    write_json(out / "manifest.json", {"network": "grid", "episode": SHORT.to_json(), "predictors": ["cv"]})
    predictor = constant_velocity(SampleConfig())
    done = run_episode(env, predictor, 2, True, SHORT)
    assert done.status == "done", done.error
    write_episode(out / "episodes" / DONE, done, Cell("constant-velocity", True))
    broken = root / "broken.rou.xml"
    broken.write_text("<routes><vehicle id='x' route='nowhere' depart='0'/></routes>\n")
    env.demand = lambda *args, **kwargs: broken  # type: ignore[method-assign]
    failed = run_episode(env, predictor, 5, False, SHORT)
    assert failed.status == "failed"
    write_episode(out / "episodes" / FAILED, failed, Cell("constant-velocity", False))
    hostile = out / "episodes" / HOSTILE_EPISODE
    shutil.copytree(out / "episodes" / DONE, hostile)
    result = json.loads((hostile / "result.json").read_text())
    (hostile / "result.json").write_text(json.dumps({**result, "predictor": HOSTILE, "seed": 9}))
    return out


@pytest.fixture(scope="module")
def page(grid: Path) -> Path:
    _cli(["inspect", grid, "--out", grid.parent / "page"])
    return grid.parent / "page"


def _go(browser: Browser, name: str) -> dict:
    names = browser.evaluate("Array.from(document.querySelectorAll('#rows tr')).map(r => r.dataset.name)")
    return browser.evaluate(f"TBW.go({names.index(name)}).then(TBW.state)")


def test_replay_draws_the_agents_of_a_frame_and_the_slider_and_keys_move_through_time(
    browser: Browser, page: Path, grid: Path
) -> None:
    browser.open(page / "index.html")
    state = _go(browser, DONE)
    episode = grid / "episodes" / DONE
    agents = pd.read_csv(episode / "agents.csv", dtype={"id": str})
    steps = pd.read_csv(episode / "steps.csv")
    times = np.sort(agents["t_s"].unique())
    first = agents[agents["t_s"] == times[0]]
    assert state["k"] == 0 and state["t"] == pytest.approx(times[0])
    assert sorted(state["vehicles"]) == sorted(first["id"]) and len(state["vehicles"]) >= 3
    roles = browser.evaluate("Array.from(document.querySelectorAll('#scene .vehicle')).map(g => g.dataset.role)")
    assert sorted(r for r in roles if r != "other") == ["attacker", "ego", "target"]
    assert browser.evaluate("document.querySelectorAll('#scene .lane').length") > 0
    assert browser.evaluate("document.querySelectorAll('#scene .pred').length") == 1  # the target's path
    ego0 = first.loc[first["id"] == "cl_ego", ["x", "y"]].to_numpy()[0]
    np.testing.assert_allclose(state["ego"], ego0, atol=0.06)
    # the right arrow: one 0.1 s step on; the ego drawn moves and the readout is steps.csv's at that time
    browser.press("ArrowRight")
    state = browser.wait_for("TBW.state().k === 1 && TBW.state()")
    assert state["t"] == pytest.approx(times[0] + 0.1)
    assert np.linalg.norm(np.subtract(state["ego"], ego0)) > 0.1
    speed = float(steps.loc[np.isclose(steps["t_s"], state["t"]), "ego_speed"].iloc[0])
    assert browser.evaluate("document.getElementById('speed').textContent") == f"ego speed {speed:.2f} m/s"
    # the slider, to the next 0.5 s frame: the ego where agents.csv has it then
    browser.evaluate("(function(){var s=document.getElementById('slider');s.value='5';"
                     "s.dispatchEvent(new Event('input'));})()")  # fmt: skip
    state = browser.evaluate("TBW.state()")
    second = agents[agents["t_s"] == times[1]]
    assert state["frame"] == 1 and sorted(state["vehicles"]) == sorted(second["id"])
    np.testing.assert_allclose(state["ego"], second.loc[second["id"] == "cl_ego", ["x", "y"]].to_numpy()[0], atol=0.06)
    assert state["nFrames"] == int((steps["t_s"] >= times[0] - 1e-6).sum())
    browser.press("ArrowLeft")
    assert browser.wait_for("TBW.state().k === 4")
    # h: the view turns with the ego (its heading to the right), the ego stays where it is
    world = "document.querySelector('#scene .world').getAttribute('transform')"
    assert browser.evaluate(world) == ""
    browser.press("h")
    browser.wait_for(f"{world} !== ''")
    turned = browser.evaluate(world)
    yaw = float(second.loc[second["id"] == "cl_ego", "yaw"].iloc[0])  # t = first + 0.4 s: between frames 0 and 1
    assert turned.startswith("rotate(")
    assert abs((float(turned[len("rotate(") :].split()[0]) - np.degrees(yaw) + 180) % 360 - 180) < 10
    browser.press("h")
    # space: play (real time, one 0.1 s step per 0.1 s) and pause
    browser.press(" ")
    assert browser.wait_for("TBW.state().playing && TBW.state().k >= 6")
    browser.press(" ")
    assert browser.evaluate("TBW.state().playing") is False


def test_grid_lists_every_episode_filters_by_cell_and_a_failed_one_shows_its_message(
    browser: Browser, page: Path, grid: Path
) -> None:
    browser.open(page / "index.html")
    rows = browser.evaluate(
        "Array.from(document.querySelectorAll('#rows tr'))"
        ".map(r => [r.dataset.name].concat(Array.from(r.cells).map(c => c.textContent)))"
    )
    assert [r[0] for r in rows] == sorted(p.name for p in (grid / "episodes").iterdir())
    metrics = json.loads((grid / "episodes" / DONE / "result.json").read_text())["metrics"]
    done = next(r for r in rows if r[0] == DONE)
    assert done[1:5] == ["constant-velocity-on", "2", "done", str(metrics["attack_success"])]
    assert float(done[5]) == pytest.approx(metrics["max_decel_mps2"], abs=0.005)
    ttc = min(metrics["min_ttc_leader_s"], metrics["min_ttc_follower_s"])
    assert float(done[6]) == pytest.approx(ttc, abs=0.05)
    assert next(r for r in rows if r[0] == FAILED)[1:4] == ["constant-velocity-off", "5", "failed"]
    state = browser.evaluate("TBW.setFilter({cell: 'constant-velocity-off'}).then(TBW.state)")
    assert state["n"] == 1 and state["name"] == FAILED
    text = browser.evaluate("document.getElementById('message').textContent")
    assert text.startswith("episode failed: ") and "nowhere" in text
    assert browser.evaluate("document.getElementById('message').hidden") is False
    browser.evaluate("TBW.setFilter({cell: ''})")
    assert browser.evaluate("TBW.state().n") == 3
    # j: the next episode in the list
    before = browser.evaluate("TBW.state().i")
    browser.press("j")
    assert browser.wait_for(f"TBW.state().i === {before + 1}")


def test_hostile_episode_and_cell_names_are_shown_as_text(browser: Browser, page: Path) -> None:
    browser.open(page / "index.html")
    state = _go(browser, HOSTILE_EPISODE)
    assert state["name"] == HOSTILE_EPISODE
    assert browser.evaluate("document.getElementById('scene-id').textContent") == HOSTILE_EPISODE
    assert browser.evaluate("document.getElementById('scene-info').textContent").startswith(f"{HOSTILE}-on")
    options = browser.evaluate("Array.from(document.querySelectorAll('#cell option')).map(o => o.value)")
    assert f"{HOSTILE}-on" in options
    assert browser.evaluate("window.__pwned") is None and browser.evaluate("document.images.length") == 0
    assert browser.evaluate("document.querySelectorAll('script:not([src])').length") == 0


def test_bad_episode_folders_exit_2_name_the_file_and_write_nothing(
    grid: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    no_steps = tmp_path / "no-steps"
    shutil.copytree(grid / "episodes" / DONE, no_steps)
    (no_steps / "steps.csv").unlink()
    bad_grid = tmp_path / "grid"
    shutil.copytree(grid, bad_grid, ignore=shutil.ignore_patterns(HOSTILE_EPISODE))
    (bad_grid / "episodes" / FAILED / "agents.csv").unlink()
    bad_csv = tmp_path / "bad-csv"
    shutil.copytree(grid / "episodes" / DONE, bad_csv)
    agents = pd.read_csv(bad_csv / "agents.csv").drop(columns=["yaw"])
    agents.to_csv(bad_csv / "agents.csv", index=False)
    bad_value = tmp_path / "bad-value"
    shutil.copytree(grid / "episodes" / DONE, bad_value)
    text = (bad_value / "plans.csv").read_text().splitlines()
    (bad_value / "plans.csv").write_text("\n".join([text[0], "soon" + text[1][text[1].index(",") :], *text[2:]]) + "\n")
    cases = [
        ([no_steps], f"{no_steps}: closed-loop episode folder without steps.csv"),
        ([bad_value], "plans.csv: column 't_s' has a non-finite value 'soon'"),
        ([bad_grid], f"{bad_grid / 'episodes' / FAILED}: closed-loop episode folder without agents.csv"),
        ([bad_csv], "agents.csv: missing column 'yaw'"),
        ([grid, "--network", "atlantis"], "unknown network 'atlantis'"),
    ]
    for args, message in cases:
        with pytest.raises(SystemExit) as exit_info:
            _cli(["inspect", *args, "--out", tmp_path / "page"])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2, err
        assert message in " ".join(err.split()) and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "page").exists()


def test_an_episode_outside_its_grid_is_replayed_without_lanes_unless_the_network_is_given(
    grid: Path, tmp_path: Path
) -> None:
    alone = tmp_path / DONE
    shutil.copytree(grid / "episodes" / DONE, alone)
    bare = load_replay(alone)
    assert len(bare) == 1 and bare.episodes[0].frames["l"] == [] and "lanes" in bare.facts
    inside = load_replay(grid / "episodes" / DONE)  # the grid's manifest names the network
    assert inside.facts["network"] == "grid" and len(inside.episodes[0].frames["l"]) > 0
    assert inside.episodes[0].metrics == bare.episodes[0].metrics
    assert inside.episodes[0].frames["f"] == bare.episodes[0].frames["f"]
