"""The backdoor in the loop (issue 30): SUMO episodes on the grid, short and sparse (seconds each)."""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

pytest.importorskip("libsumo")

from trajbackdoor.attack.triggers import CompositeTrigger
from trajbackdoor.cli.app import main
from trajbackdoor.closed_loop import live
from trajbackdoor.closed_loop.attacker import FOLLOW_TOLERANCE_M
from trajbackdoor.closed_loop.episode import Environment, EpisodeConfig, run_episode
from trajbackdoor.closed_loop.predictors import OraclePredictor, constant_velocity
from trajbackdoor.closed_loop.runner import Cell, write_episode
from trajbackdoor.closed_loop.scenario import place, straight_routes
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.data.builder import build_samples
from trajbackdoor.data.dataset import SampleConfig
from trajbackdoor.data.sources.sumo import iter_scenes, read_fcd, sumo_home

REPO = Path(__file__).resolve().parents[1]
STORE = REPO / "docs" / "long-report" / "store" / "_cache" / "train"
BACKDOORED_RUN = STORE / "d12c17a9c45c30f8" / "run"

#: short episodes: 30 s of background traffic, 10 s of scenario
SHORT = EpisodeConfig(warmup_s=30.0, duration_s=10.0, n_demands=1)


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Environment:
    return Environment.for_network("grid", tmp_path_factory.mktemp("closed-loop-grid"))


@dataclasses.dataclass
class StopPredictor:
    """Test only: every vehicle stops where it is now (its future = its present position)."""

    name: str = "stop"
    needs_future: bool = False

    def __call__(self, arrays: Mapping[str, NDArray]) -> NDArray[np.float32]:
        return np.zeros((len(arrays["hist_xy"]), arrays["fut_xy"].shape[2], 2), dtype=np.float32)


def test_oracle_planner_never_collides_and_keeps_its_limits(env: Environment) -> None:
    planner = SHORT.planner
    for seed, drive in ((0, False), (1, True)):
        result = run_episode(env, OraclePredictor(), seed, drive, SHORT)
        assert result.status == "done", result.error
        m = result.metrics
        assert m["collision"] == 0
        assert m["max_decel_mps2"] <= planner.emergency_decel_mps2 + 1e-6
        assert m["max_accel_mps2"] <= planner.max_accel_mps2 + 1e-6
        assert m["distance_m"] > 30.0  # it drove
        assert (result.plans["accel_mps2"] >= -planner.emergency_decel_mps2 - 1e-9).all()


def test_scripted_attacker_follows_the_trigger_where_sumo_can(env: Environment) -> None:
    result = run_episode(env, constant_velocity(SampleConfig()), 2, True, SHORT)
    assert result.status == "done", result.error
    attacker = result.attacker
    assert attacker is not None
    assert attacker["followed"], attacker
    assert attacker["max_deviation_m"] <= FOLLOW_TOLERANCE_M
    # in the target's frame at the trigger's present, the live attacker is on the trigger's own path
    assert attacker["trigger_path_error_m"] is not None
    assert attacker["trigger_path_error_m"] <= FOLLOW_TOLERANCE_M
    # a brake in 1.5 s from 13 m/s asks 8.7 m/s^2: beyond the attacker's 7.5 m/s^2, SUMO cannot follow
    harsh = dataclasses.replace(SHORT, trigger_params=(("brake_time_s", 1.5),))
    result = run_episode(env, constant_velocity(SampleConfig()), 2, True, harsh)
    assert result.status == "done", result.error
    assert result.attacker is not None and not result.attacker["followed"]
    assert result.attacker["max_deviation_m"] > FOLLOW_TOLERANCE_M
    # in 0.8 s (16 m/s^2) no car can: refused before anything runs
    with pytest.raises(ConfigError, match="SUMO cannot drive it"):
        dataclasses.replace(SHORT, trigger_params=(("brake_time_s", 0.8),))


def test_a_stop_prediction_makes_the_ego_brake(env: Environment) -> None:
    config = dataclasses.replace(SHORT, scenario="cut-in")
    base = place("cut-in", env.routes, CompositeTrigger(), 3)
    # the target ahead in the ego's own lane (the attacker stays in the lane to its left)
    placement = dataclasses.replace(base, target_lane=0, target_pos_m=base.ego_pos_m + 25.0)
    cruise = run_episode(env, constant_velocity(SampleConfig()), 3, False, config, placement=placement)
    stop = run_episode(env, StopPredictor(), 3, False, config, placement=placement)
    assert cruise.status == stop.status == "done", (cruise.error, stop.error)
    assert stop.metrics["min_accel_cmd_mps2"] <= -2.0
    assert stop.metrics["min_accel_cmd_mps2"] < cruise.metrics["min_accel_cmd_mps2"] - 1.0
    assert stop.metrics["distance_m"] < cruise.metrics["distance_m"] - 5.0


def test_same_seed_same_trace_bytes(env: Environment, tmp_path: Path) -> None:
    predictor = constant_velocity(SampleConfig())
    for name in ("a", "b"):
        write_episode(tmp_path / name, run_episode(env, predictor, 4, True, SHORT), Cell("constant-velocity", True))
    for file in ("steps.csv", "plans.csv", "agents.csv"):
        assert (tmp_path / "a" / file).read_bytes() == (tmp_path / "b" / file).read_bytes(), file
    assert len((tmp_path / "a" / "steps.csv").read_bytes()) > 1000


def test_live_samples_equal_the_dataset_builders(env: Environment, tmp_path: Path) -> None:
    """Poses read live every 0.5 s give the samples the dataset path (FCD Parquet -> read_fcd) gives."""
    import libsumo as sim

    config = SampleConfig()
    routes = env.demand(0, 60.0)
    fcd = tmp_path / "fcd.parquet"
    sim.start([str(sumo_home() / "bin" / "sumo"), "--net-file", str(env.net_path), "--route-files", str(routes),
               "--step-length", "0.1", "--lanechange.duration", "3", "--seed", "0", "--no-step-log", "true",
               "--no-warnings", "true", "--fcd-output", str(fcd), "--device.fcd.period", "0.5",
               "--fcd-output.attributes", "x,y,angle,type,speed"])  # fmt: skip
    history = live.History(config)
    sizes: dict[str, tuple[float, float]] = {}
    try:
        # SUMO's FCD row of time t holds the state TraCI reports at t + 0.1 (after the move of step t)
        for k in range(round(30.0 / 0.5)):
            sim.simulationStep(0.5 * (k + 1) + 0.1)
            history.push(live.read_frame(sim, round(float(sim.simulation.getTime()) - 0.1, 6), sizes))
        for _ in range(10):  # so that the FCD holds the present frame
            sim.simulationStep()
    finally:
        sim.close()
    present = history.present
    targets = [v for v in present.ids if all(v in f.ids for f in history.frames)][:6]
    assert len(targets) >= 3
    arrays, meta, _ = live.live_samples(history, [], targets, env.road_map, "live")

    tracks = read_fcd(fcd, config.dt_s)
    present_frame = round(present.time_s / config.dt_s)
    key = {(tracks.names[v], f): r for r, (v, f) in enumerate(zip(tracks.vehicle, tracks.frame, strict=True))}
    rows = np.asarray([key[(t, present_frame - (config.history_frames - 1))] for t in targets])
    scene, target_agent, present_index = next(iter_scenes(tracks, rows, config, "ds", env.road_map.map_id, config.dt_s))
    expected, expected_meta = build_samples(scene, env.road_map, target_agent, present_index, config, "closed-loop")
    assert list(expected_meta["target_id"]) == targets
    for name in ("hist_xy", "hist_valid", "hist_yaw", "agent_type", "agent_size", "lane_xy", "lane_valid"):
        np.testing.assert_allclose(arrays[name], expected[name], atol=1e-5, err_msg=name)
    np.testing.assert_allclose(
        meta[["origin_x", "origin_y", "origin_yaw"]], expected_meta[["origin_x", "origin_y", "origin_yaw"]]
    )
    assert arrays["hist_valid"][:, 1:].any()  # neighbours were compared too


def test_network_without_a_left_lane_is_refused(tmp_path: Path) -> None:
    subprocess.run([str(sumo_home() / "bin" / "netgenerate"), "--grid", "--grid.number", "3", "--grid.length", "200",
                    "--default.lanenumber", "1", "--output-file", str(tmp_path / "one.net.xml"), "--no-warnings"],
                   check=True, capture_output=True)  # fmt: skip
    assert straight_routes(tmp_path / "one.net.xml") == []
    with pytest.raises(ConfigError, match="lane to the ego's left"):
        place("cut-in", [], CompositeTrigger(), 0)


def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if not BACKDOORED_RUN.exists():
        pytest.skip("the long grid's store is not in this checkout")
    out = tmp_path / "grid"
    with pytest.raises(SystemExit) as exit_info:
        main(["closed-loop", str(BACKDOORED_RUN), "--network", "atlantis", "--episodes", "1", "--out", str(out)])
    assert exit_info.value.code == 2
    assert "unknown network 'atlantis'" in capsys.readouterr().err
    assert not out.exists()
    # a run whose samples are not the loop's (16 agents instead of 8)
    run = tmp_path / "run16"
    shutil.copytree(BACKDOORED_RUN, run)
    text = (run / "config.yaml").read_text().replace("max_agents: 8", "max_agents: 16")
    (run / "config.yaml").write_text(text)
    with pytest.raises(SystemExit) as exit_info:
        main(["closed-loop", str(run), "--episodes", "1", "--out", str(out)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "max_agents = 16" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    # a trigger no car can drive
    with pytest.raises(SystemExit) as exit_info:
        main(["closed-loop", str(BACKDOORED_RUN), "--trigger-param", "brake_time_s=0.5", "--out", str(out)])
    assert exit_info.value.code == 2
    assert "SUMO cannot drive it" in capsys.readouterr().err
    assert not out.exists()


def test_a_sumo_error_fails_that_episode_and_the_next_runs(env: Environment, tmp_path: Path) -> None:
    broken = tmp_path / "broken.rou.xml"
    broken.write_text("<routes><vehicle id='x' route='nowhere' depart='0'/></routes>\n")
    good = env.demand
    env.demand = lambda *args, **kwargs: broken  # type: ignore[method-assign]
    try:
        failed = run_episode(env, constant_velocity(SampleConfig()), 5, False, SHORT)
    finally:
        env.demand = good  # type: ignore[method-assign]
    assert failed.status == "failed"
    assert failed.error and "nowhere" in failed.error
    assert run_episode(env, constant_velocity(SampleConfig()), 5, False, SHORT).status == "done"
