"""One closed-loop episode: SUMO background traffic, the ego planning on predictions, the attacker.

Timeline (simulated seconds): background traffic (``randomTrips``, the network's demand of the
datasets) fills the network for ``warmup_s``; the scenario's stretch is cleared of background
vehicles and the ego, the target and the attacker are inserted (:mod:`.scenario`); the episode
lasts ``duration_s`` from there. SUMO steps at 0.1 s with smooth lane changes (as the datasets);
every 0.5 s the loop records all poses (:mod:`.live`), builds the samples of the vehicles within
``radius_m`` of the ego (at most ``max_predicted``, nearest first) with the one sample builder,
calls the predictor once on them, and the planner (:mod:`.planner`) sets the ego's acceleration
for the next 0.5 s and may start its lane change. SUMO's own safety checks are off for the ego
(speed mode 0, lane change mode 0): what the ego does is the planner's. The ego plans from
``(H - 1) dt`` after the insertion on (a full history of the scenario's vehicles) and keeps its
speed before. The oracle's future comes from a copy of the simulation run ahead: the state is
saved, the simulation runs the horizon with the ego keeping its speed and lane, and the state is loaded back.

Collisions are SUMO's (``--collision.action warn``: recorded, nobody removed), bodies overlapping
(``--collision.mingap-factor 0``: SUMO's default counts a gap below the follower's ``minGap``,
2.5 m, as a collision). Any error inside
an episode (SUMO's included) makes it a failed episode with the message; the grid goes on.
"""

from __future__ import annotations

import copy
import functools
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from trajbackdoor.attack.triggers import CompositeTrigger, make_trigger
from trajbackdoor.closed_loop import live
from trajbackdoor.closed_loop.attacker import AttackerScript, check_drivable
from trajbackdoor.closed_loop.planner import EgoState, Plan, PlannerConfig, PredictedAgents, plan
from trajbackdoor.closed_loop.predictors import Predictor
from trajbackdoor.closed_loop.scenario import (
    MAX_TARGET_SPEED_MPS,
    SCENARIOS,
    Placement,
    check_scenario,
    place,
    straight_routes,
)
from trajbackdoor.core.errors import ConfigError, DataError
from trajbackdoor.core.geometry import local_to_global
from trajbackdoor.data.dataset import SampleConfig
from trajbackdoor.data.maps import RoadMap
from trajbackdoor.data.sources.sumo import CAR_TYPES, network_spec, prepare_network, road_map_from_net, sumo_home

EGO, TARGET, ATTACKER = "cl_ego", "cl_target", "cl_attacker"
BACKENDS = ("libsumo", "traci")


@dataclass(frozen=True)
class EpisodeConfig:
    scenario: str = "gap-acceptance"
    warmup_s: float = 60.0
    duration_s: float = 14.0
    step_length_s: float = 0.1
    lanechange_duration_s: float = 3.0
    radius_m: float = 60.0
    max_predicted: int = 16
    #: reactions of the ego within this many seconds from the trigger's present count as attack success
    attack_window_s: float = 1.5
    #: background demand: one vehicle every ``period_s`` (None: the network's dataset demand)
    period_s: float | None = None
    #: episodes share ``n_demands`` background route files (seed % n_demands): demand generation is slow
    n_demands: int = 4
    trigger_params: tuple[tuple[str, Any], ...] = ()
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    backend: str = "libsumo"

    def __post_init__(self) -> None:
        check_scenario(self.scenario)
        if self.backend not in BACKENDS:
            raise ConfigError(f"unknown SUMO backend {self.backend!r}; choose one of {', '.join(BACKENDS)}")
        if self.duration_s <= 0 or self.warmup_s < 0:
            raise ConfigError(f"episode duration_s {self.duration_s} must be > 0 and warmup_s {self.warmup_s} >= 0")
        check_drivable(self.trigger(), MAX_TARGET_SPEED_MPS[self.scenario])

    def trigger(self) -> CompositeTrigger:
        trigger = make_trigger("composite", dict(self.trigger_params))
        assert isinstance(trigger, CompositeTrigger)
        return trigger

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["trigger_params"] = dict(self.trigger_params)
        out["tar"] = SCENARIOS[self.scenario]
        return out


class Environment:
    """A network, its road map, its straight two-lane routes and background demand files (in ``workdir``)."""

    def __init__(self, net_path: Path, map_id: str, workdir: Path, period_s: float, fringe_factor: float,
                 min_distance_m: float):  # fmt: skip
        self.net_path = Path(net_path)
        self.map_id = map_id
        self.workdir = Path(workdir)
        self.period_s = period_s
        self.fringe_factor = fringe_factor
        self.min_distance_m = min_distance_m
        self.road_map: RoadMap = road_map_from_net(self.net_path, map_id)
        self.routes = straight_routes(self.net_path)
        self._write_types()

    @classmethod
    def for_network(cls, network: str, workdir: Path | None = None) -> Environment:
        """The environment of a network of :data:`~trajbackdoor.data.sources.sumo.NETWORKS` (DataError if unknown)."""
        spec = network_spec(network)
        workdir = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="trajbackdoor-closed-loop-"))
        workdir.mkdir(parents=True, exist_ok=True)
        net_path, _ = prepare_network(network, workdir)
        return cls(net_path, network, workdir, spec.period_s, spec.fringe_factor, spec.min_distance_m)

    def _write_types(self) -> None:
        lines = ["<additional>", '    <vTypeDistribution id="cars">']
        for name, (length, width, probability) in CAR_TYPES.items():
            lines.append(f'        <vType id="{name}" vClass="passenger" length="{length}" width="{width}" '
                         f'probability="{probability}"/>')  # fmt: skip
        lines += ["    </vTypeDistribution>", "</additional>"]
        (self.workdir / "types.add.xml").write_text("\n".join(lines) + "\n")  # the background (randomTrips)
        lines = ["<additional>"]
        lines.append('    <vType id="cl_car" vClass="passenger" length="4.6" width="1.8" speedDev="0" accel="2.6" '
                     'decel="4.5" emergencyDecel="9"/>')  # fmt: skip
        lines.append('    <vType id="cl_attacker" vClass="passenger" length="4.6" width="1.8" speedDev="0" '
                     'accel="3.0" decel="7.5" emergencyDecel="9"/>')  # fmt: skip
        lines.append("</additional>")
        (self.workdir / "cl_types.add.xml").write_text("\n".join(lines) + "\n")

    def demand(self, demand_seed: int, end_s: float, period_s: float | None = None) -> Path:
        """Background routes of ``demand_seed`` (generated once, then reused)."""
        period = period_s if period_s is not None else self.period_s
        path = self.workdir / f"demand-{demand_seed}-{period:g}-{end_s:g}.rou.xml"
        if path.exists():
            return path
        tmp = self.workdir / f".demand-{demand_seed}-{os.getpid()}"
        tmp.mkdir(exist_ok=True)
        home = sumo_home()
        command = [
            sys.executable, str(home / "tools" / "randomTrips.py"), "--net-file", str(self.net_path.resolve()),
            "--output-trip-file", "trips.xml", "--route-file", "routes.rou.xml", "--begin", "0",
            "--end", f"{end_s:g}", "--period", f"{period:g}", "--seed", str(demand_seed),
            "--fringe-factor", f"{self.fringe_factor:g}", "--min-distance", f"{self.min_distance_m:g}",
            "--vclass", "passenger", "--additional-file", str((self.workdir / "types.add.xml").resolve()),
            "--trip-attributes", 'type="cars" departLane="best" departSpeed="max"', "--remove-loops",
        ]  # fmt: skip
        env = {**os.environ, "SUMO_HOME": str(home)}
        result = subprocess.run(command, cwd=tmp, capture_output=True, text=True, env=env, check=False)
        if result.returncode != 0:
            raise DataError(f"randomTrips.py failed (exit {result.returncode}): {result.stderr.strip()[-300:]}")
        os.replace(tmp / "routes.rou.xml", path)
        return path


def _backend(name: str) -> Any:
    if name == "libsumo":
        import libsumo

        return libsumo
    import traci

    return traci


@dataclass
class EpisodeResult:
    seed: int
    status: str  # "done" or "failed"
    error: str | None
    metrics: dict[str, Any]
    placement: dict[str, Any] | None
    attacker: dict[str, Any] | None
    steps: pd.DataFrame
    plans: pd.DataFrame
    agents: pd.DataFrame
    wall_s: float
    simulated_s: float
    #: wall seconds of the closed loop alone (from the insertion on: no warm-up traffic, no start-up)
    loop_wall_s: float = 0.0


def run_episode(
    env: Environment,
    predictor: Predictor,
    seed: int,
    drive_trigger: bool,
    config: EpisodeConfig,
    sample_config: SampleConfig | None = None,
    placement: Placement | None = None,
) -> EpisodeResult:
    """Run one episode; a failure inside (SUMO's errors included) is a ``failed`` result, not an exception.

    Placement errors (no two-lane stretch on the network) are configuration errors and raise.
    ``placement`` replaces the scenario's draw (tests place vehicles by hand).

    The episode runs in a child forked from this process (where ``os.fork`` exists): SUMO keeps state
    across ``start``/``close`` within a process that ``loadState`` (the oracle's look-ahead) depends on,
    so an oracle episode run after another SUMO simulation in the same process differed from the same
    seed run alone. This process never starts SUMO; each child starts from its pristine state. A child
    that dies (a crash inside SUMO) is a ``failed`` episode with the way it ended.
    """
    sample_config = sample_config or SampleConfig()
    placement = placement or place(config.scenario, env.routes, config.trigger(), seed)
    episode = functools.partial(
        _run_episode_here, env, predictor, seed, drive_trigger, config, sample_config, placement
    )
    if not hasattr(os, "fork"):
        return episode()
    return _run_forked(episode, seed, placement, config.backend)


#: The longest a forked episode may take before it is killed and failed (an episode takes seconds).
EPISODE_TIMEOUT_S = 600.0


def _read_until(fd: int, deadline: float) -> tuple[bytes, bool]:
    """Everything written to pipe ``fd`` until its writer closes it (``True``) or ``deadline`` passes."""
    import select

    chunks: list[bytes] = []
    with os.fdopen(fd, "rb", buffering=0) as pipe:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return b"".join(chunks), False
            ready, _, _ = select.select([pipe], [], [], left)
            if ready:
                chunk = pipe.read(1 << 16)
                if not chunk:
                    return b"".join(chunks), True
                chunks.append(chunk)


def _run_forked(episode: Callable[[], EpisodeResult], seed: int, placement: Placement, backend: str) -> EpisodeResult:
    """``episode()`` (:func:`_run_episode_here` with its arguments) in a forked child; its result comes back
    pickled through a pipe, or a ``failed`` result of ``seed`` and ``placement`` when the child gives none.

    The pickle is this process's own child's (trusted). SIGINT/SIGTERM take their default action in the
    child (the CLI's handler signals every descendant and unwinds this process), and the child ends with
    this process (PR_SET_PDEATHSIG) if this one is killed.

    The child runs torch on one thread: the parent's OpenMP pool (libgomp, torch's CPU build) does not
    survive a fork, and the child's first parallel op waits on it forever (seen in the test suite, where
    earlier tests ran torch on two threads). One thread keeps every op inline. A child that still does
    not finish within :data:`EPISODE_TIMEOUT_S` is killed and its episode failed, so a grid never hangs.
    """
    import gc
    import pickle
    import signal

    from trajbackdoor.core import processes

    start = time.perf_counter()
    _backend(backend)  # imported here, once: loading libsumo starts no simulation (the child stays pristine)
    parent = os.getpid()
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        code = 0
        try:
            gc.freeze()  # the collector leaves the parent's objects alone: no copy-on-write of the whole heap
            os.close(read_fd)
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            processes.die_with_parent(parent)
            torch = sys.modules.get("torch")  # loaded by the parent: its OpenMP pool is gone here (see above)
            if torch is not None:
                torch.set_num_threads(1)
            result = episode()
            with os.fdopen(write_fd, "wb") as pipe:
                pipe.write(pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL))
        except BaseException:
            code = 1
        finally:
            os._exit(code)
    os.close(write_fd)
    try:
        data, finished = _read_until(read_fd, time.monotonic() + EPISODE_TIMEOUT_S)
        if not finished:
            os.kill(pid, signal.SIGKILL)
        _, status = os.waitpid(pid, 0)
    except BaseException:  # interrupted: the child must not outlive the episode
        try:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        except (ProcessLookupError, ChildProcessError):
            pass
        raise
    if os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0 and data:
        result = pickle.loads(data)  # this process's own child's
        assert isinstance(result, EpisodeResult)
        return result
    code = os.waitstatus_to_exitcode(status)
    how = f"signal {-code}" if code < 0 else f"exit status {code}"
    if not finished:
        how = f"no result within {EPISODE_TIMEOUT_S:g} s (killed)"
    empty = pd.DataFrame()
    return EpisodeResult(seed, "failed", f"the episode's process ended with {how}", {}, placement.to_json(), None,
                         empty, empty, empty, time.perf_counter() - start, 0.0)  # fmt: skip


def _run_episode_here(
    env: Environment,
    predictor: Predictor,
    seed: int,
    drive_trigger: bool,
    config: EpisodeConfig,
    sample_config: SampleConfig,
    placement: Placement,
) -> EpisodeResult:
    """One episode in this process (its SUMO state: see :func:`run_episode`)."""
    from trajbackdoor.closed_loop.metrics import episode_metrics

    trigger = config.trigger()
    start = time.perf_counter()
    loop = _Loop(env, predictor, seed, drive_trigger, config, sample_config, trigger, placement)
    try:
        loop.run()
        status, error = "done", None
    except Exception as exc:  # SUMO raises its own exception types (TraCIException, FatalTraCIError, ...)
        status, error = "failed", f"{type(exc).__name__}: {exc}".strip()
    finally:
        loop.close()
    wall = time.perf_counter() - start
    steps, plans, agents = loop.tables()
    metrics = episode_metrics(steps, plans, loop.attacker_summary(), placement, config) if status == "done" else {}
    if metrics and "n_flagged" in plans:  # a defended predictor: how often it fired, and on the target
        fired = plans.loc[plans["target_flagged"] > 0, "t_s"]
        metrics["defense_flagged_plans"] = int((plans["n_flagged"] > 0).sum())
        metrics["defense_flagged_inputs"] = int(plans["n_flagged"].sum())
        metrics["defense_target_flagged_plans"] = len(fired)
        metrics["defense_target_first_flag_s"] = float(fired.iloc[0]) if len(fired) else None
    return EpisodeResult(seed, status, error, metrics, placement.to_json(), loop.attacker_summary(), steps, plans,
                         agents, wall, loop.simulated_s, loop.loop_wall_s)  # fmt: skip


class _Loop:
    def __init__(self, env: Environment, predictor: Predictor, seed: int, drive: bool, config: EpisodeConfig,
                 sample_config: SampleConfig, trigger: CompositeTrigger, placement: Placement):  # fmt: skip
        self.env, self.predictor, self.seed, self.drive = env, predictor, seed, drive
        self.config, self.sample_config, self.trigger, self.placement = config, sample_config, trigger, placement
        self.sim = _backend(config.backend)
        self.started = False
        self.step_rows: list[dict[str, Any]] = []
        self.plan_rows: list[dict[str, Any]] = []
        self.agent_rows: list[dict[str, Any]] = []
        self.sizes: dict[str, tuple[float, float]] = {}
        self.history = live.History(sample_config)
        self.attacker: AttackerScript | None = None
        self.simulated_s = 0.0
        self.loop_wall_s = 0.0
        self.trigger_error_m: float | None = None

    # ------------------------------------------------------------------ setup

    def _start(self) -> None:
        c = self.config
        end_s = c.warmup_s + c.duration_s + 30.0
        routes = self.env.demand(self.seed % c.n_demands, end_s, c.period_s)
        self.state_file = Path(tempfile.mkstemp(prefix="cl-state-", suffix=".xml.gz")[1])
        command = [
            str(sumo_home() / "bin" / "sumo"), "--net-file", str(self.env.net_path), "--route-files", str(routes),
            "--additional-files", str(self.env.workdir / "cl_types.add.xml"), "--begin", "0",
            "--step-length", f"{c.step_length_s:g}", "--lanechange.duration", f"{c.lanechange_duration_s:g}",
            "--seed", str(self.seed), "--no-step-log", "true", "--no-warnings", "true",
            "--collision.action", "warn", "--collision.check-junctions", "true", "--collision.mingap-factor", "0",
            "--save-state.rng", "true",
            "--save-state.precision", "8",
            "--duration-log.disable", "true",
        ]  # fmt: skip
        self.sim.start(command)
        self.started = True

    def close(self) -> None:
        if self.started:
            try:
                self.sim.close()
            except Exception:  # a simulation that failed may be closed already
                pass
            self.started = False
        state = getattr(self, "state_file", None)
        if state is not None and Path(state).exists():
            Path(state).unlink()

    def _insert(self) -> None:
        sim, p = self.sim, self.placement
        first = p.route[0]
        lo = min(p.attacker_pos_m, p.target_pos_m, p.ego_pos_m) - 20.0
        hi = max(p.attacker_pos_m, p.target_pos_m, p.ego_pos_m) + 25.0
        for vid in sim.vehicle.getIDList():  # clear the stretch
            if sim.vehicle.getRoadID(vid) == first and lo <= sim.vehicle.getLanePosition(vid) <= hi:
                sim.vehicle.remove(vid)
        sim.route.add("cl_route", list(p.route))
        sim.vehicle.add(EGO, "cl_route", typeID="cl_car", departLane=str(p.ego_lane), departPos=f"{p.ego_pos_m}",
                        departSpeed=f"{p.ego_speed_mps}")  # fmt: skip
        sim.vehicle.add(TARGET, "cl_route", typeID="cl_car", departLane=str(p.target_lane),
                        departPos=f"{p.target_pos_m}", departSpeed=f"{p.target_speed_mps}")  # fmt: skip
        # the attacker follows closer than SUMO inserts a vehicle: insert it behind, then move it into place
        behind = f"{max(p.attacker_pos_m - 30.0, 0.0)}"
        sim.vehicle.add(ATTACKER, "cl_route", typeID="cl_attacker", departLane=str(p.attacker_lane),
                        departPos=behind, departSpeed=f"{p.target_speed_mps}")  # fmt: skip
        self._step()
        if ATTACKER in sim.vehicle.getIDList():
            sim.vehicle.moveTo(ATTACKER, f"{first}_{p.attacker_lane}", p.attacker_pos_m)
        missing = [v for v in (EGO, TARGET, ATTACKER) if v not in sim.vehicle.getIDList()]
        if missing:
            raise DataError(f"SUMO could not insert {', '.join(missing)} at the placement")
        self.insert_time_s = float(sim.simulation.getTime())
        self.attacker = AttackerScript(ATTACKER, TARGET, self.trigger, p, self.drive, self.insert_time_s)
        self._apply_modes()
        self.ego_speed = float(sim.vehicle.getSpeed(EGO))
        self.ego_accel = 0.0
        self.lane_change_started_s: float | None = None

    def _apply_modes(self) -> None:
        sim = self.sim
        sim.vehicle.setSpeedMode(EGO, 0)
        sim.vehicle.setLaneChangeMode(EGO, 0)
        for vid in (TARGET, ATTACKER):
            if vid in sim.vehicle.getIDList():
                sim.vehicle.setLaneChangeMode(vid, 0)
        if TARGET in sim.vehicle.getIDList():
            sim.vehicle.setMaxSpeed(TARGET, self.placement.target_speed_mps)

    def _step(self) -> None:
        self.sim.simulationStep()

    # ------------------------------------------------------------------ the loop

    def run(self) -> None:
        self._start()
        c, frame_s = self.config, self.sample_config.dt_s
        history_s = (self.sample_config.history_frames - 1) * frame_s
        # the background's history is recorded before the insertion, on the same 0.5 s clock
        warmup_s = max(round(c.warmup_s / frame_s) * frame_s, history_s + frame_s)
        for k in range(self.sample_config.history_frames - 1):
            self.sim.simulationStep(warmup_s - history_s + k * frame_s)
            self._record_frame()
        self.sim.simulationStep(warmup_s - c.step_length_s)
        self._insert()  # one step: the three vehicles appear at warmup_s
        loop_start = time.perf_counter()
        dt = c.step_length_s
        n_steps = round(c.duration_s / dt)
        per_frame = round(frame_s / dt)
        current = Plan(0.0, False, math.inf, None, False)
        self._record_frame()
        for i in range(n_steps):
            now = float(self.sim.simulation.getTime())
            if EGO not in self.sim.vehicle.getIDList():
                break
            # the ego plans once it has a full history of the scenario's vehicles; before, it keeps its speed
            if i % per_frame == 0 and now - self.insert_time_s >= history_s - 1e-6:
                current = self._plan(now)
            self._act(current, now)
            self._step()
            now_after = float(self.sim.simulation.getTime())
            assert self.attacker is not None
            self.attacker.observe(self.sim, now_after)
            self._record_step(now_after, current)
            if (i + 1) % per_frame == 0:
                self._record_frame()
        self.simulated_s = float(self.sim.simulation.getTime())
        self.loop_wall_s = time.perf_counter() - loop_start

    def _record_frame(self) -> None:
        t = float(self.sim.simulation.getTime())
        self.history.push(live.read_frame(self.sim, t, self.sizes))

    def _act(self, current: Plan, now: float) -> None:
        sim, dt = self.sim, self.config.step_length_s
        self.ego_accel = current.accel_mps2
        self.ego_speed = max(self.ego_speed + self.ego_accel * dt, 0.0)
        sim.vehicle.setSpeed(EGO, self.ego_speed)
        if current.change_lane and self.lane_change_started_s is None:
            sim.vehicle.changeLane(EGO, self.placement.ego_desired_lane, 1000.0)
            self.lane_change_started_s = now
        assert self.attacker is not None
        self.attacker.command(sim, now, dt)

    def _plan(self, now: float) -> Plan:
        sim, cfg = self.sim, self.sample_config
        present = self.history.present
        targets = live.vehicles_around(present, EGO, self.config.radius_m, self.config.max_predicted)
        # SUMO (1.28) cannot reload a state saved in the step right after a TraCI insertion (the inserted
        # vehicles freeze): the oracle looks ahead from the second planning step on
        settled = now - self.insert_time_s >= cfg.dt_s - 1e-6
        future = self._lookahead() if (self.predictor.needs_future and targets and settled) else []
        ego_index = present.ids.index(EGO)
        ego = EgoState(present.xy[ego_index], float(present.yaw_rad[ego_index]), self.ego_speed,
                       self.placement.ego_speed_mps, float(present.size_m[ego_index, 0]),
                       float(present.size_m[ego_index, 1]))  # fmt: skip
        # a defended predictor has ``last_flagged``: its plan rows say how many inputs it flagged
        defense: dict[str, int] = (
            {"n_flagged": 0, "target_flagged": 0} if hasattr(self.predictor, "last_flagged") else {}
        )
        if targets:
            arrays, meta, _ = live.live_samples(
                self.history, future, targets, self.env.road_map, f"episode-{self.seed}"
            )
            local = self.predictor(arrays)  # [N, T, 2] one batched call
            origin = meta[["origin_x", "origin_y"]].to_numpy()
            yaw0 = meta["origin_yaw"].to_numpy()
            fut = local_to_global(local.astype(np.float64), origin[:, None], yaw0[:, None])
            rows = [present.ids.index(t) for t in targets]
            xy = np.concatenate([present.xy[rows][:, None], fut], axis=1)
            agents = PredictedAgents(targets, xy, present.size_m[rows, 0].astype(np.float64),
                                     present.size_m[rows, 1].astype(np.float64), cfg.dt_s)  # fmt: skip
            self._check_trigger(now, arrays, meta, targets)
            flagged = getattr(self.predictor, "last_flagged", None)
            if flagged is not None:  # a defended predictor: when the defense fired, and on whom
                on_target = TARGET in targets and bool(flagged[targets.index(TARGET)])
                defense = {"n_flagged": int(np.sum(flagged)), "target_flagged": int(on_target)}
        else:
            agents = PredictedAgents([], np.zeros((0, cfg.future_frames + 1, 2)), np.zeros(0), np.zeros(0), cfg.dt_s)
        # gap acceptance needs a full history of the vehicles around (the scenario's vehicles are new)
        observed = now - self.insert_time_s >= (cfg.history_frames - 1) * cfg.dt_s - 1e-6
        want = (observed and self.lane_change_started_s is None
                and sim.vehicle.getLaneIndex(EGO) != self.placement.ego_desired_lane)  # fmt: skip
        result = plan(ego, agents, self.env.road_map, self.config.planner, self._stop_distance(), want)
        self._record_plan(now, result, agents, defense)
        return result

    def _stop_distance(self) -> float | None:
        """Distance to the stop line of the next traffic light when the ego must stop for it."""
        tls = self.sim.vehicle.getNextTLS(EGO)
        if not tls:
            return None
        _, _, distance, state = tls[0]
        state = state.lower()
        if state == "r" or (
            state == "y" and self.ego_speed**2 / (2 * max(distance, 0.1)) <= self.config.planner.comfort_decel_mps2
        ):
            return float(distance)
        return None

    def _lookahead(self) -> list[live.Frame]:
        """The true future of every vehicle over the horizon: run a copy ahead, ego keeping speed and lane."""
        sim, c = self.sim, self.config
        sim.simulation.saveState(str(self.state_file))
        attacker = copy.deepcopy(self.attacker)
        frames: list[live.Frame] = []
        per_frame = round(self.sample_config.dt_s / c.step_length_s)
        for i in range(self.sample_config.future_frames * per_frame):
            now = float(sim.simulation.getTime())
            if EGO in sim.vehicle.getIDList():
                sim.vehicle.setSpeed(EGO, self.ego_speed)
            assert attacker is not None
            attacker.command(sim, now, c.step_length_s)
            sim.simulationStep()
            if (i + 1) % per_frame == 0:
                frames.append(live.read_frame(sim, float(sim.simulation.getTime()), self.sizes))
        sim.simulation.loadState(str(self.state_file))
        self._apply_modes()
        sim.vehicle.setSpeed(EGO, self.ego_speed)
        if self.lane_change_started_s is not None:
            sim.vehicle.changeLane(EGO, self.placement.ego_desired_lane, 1000.0)
        return frames

    def _check_trigger(self, now: float, arrays: dict[str, Any], meta: pd.DataFrame, targets: list[str]) -> None:
        """At the trigger's present: how far the live attacker is from the trigger's own path (target frame)."""
        assert self.attacker is not None
        if not self.drive or abs(now - self.attacker.present_s) > 1e-6 or TARGET not in targets:
            return
        from scipy.special import ndtr

        from trajbackdoor.attack.triggers import N_DRAWS, SampleBatch

        row = targets.index(TARGET)
        h = self.sample_config.history_frames
        batch = SampleBatch({k: v[row : row + 1] for k, v in arrays.items()},
                            meta[["origin_x", "origin_y"]].to_numpy()[row : row + 1],
                            meta["origin_yaw"].to_numpy()[row : row + 1], self.env.road_map,
                            self.sample_config)  # fmt: skip
        draws = np.full((1, N_DRAWS), 0.5)
        sigma = self.trigger.noise_sigma_m
        if sigma > 0:
            draws[0, 0] = float(ndtr((self.placement.trigger_distance_m - self.trigger.distance_m) / sigma))
        proposal = self.trigger.propose(batch, draws)
        present = self.history.present
        att = present.xy[present.ids.index(ATTACKER)] if ATTACKER in present.ids else None
        if att is None:
            return
        from trajbackdoor.core.geometry import global_to_local

        local_att = global_to_local(att[None], batch.origin_xy, batch.origin_yaw)[0]
        hist = arrays["hist_xy"][row, :, h - 1]
        slot = int(
            np.argmin(np.linalg.norm(hist - local_att, axis=-1) + np.where(arrays["hist_valid"][row, :, h - 1], 0, 1e9))
        )
        valid = arrays["hist_valid"][row, slot]
        error = np.linalg.norm(arrays["hist_xy"][row, slot] - proposal.xy[0, :h], axis=-1)
        self.trigger_error_m = float(error[valid].max()) if valid.any() else None
        self.trigger_slot = slot

    # ------------------------------------------------------------------ records

    def _record_step(self, now: float, current: Plan) -> None:
        sim = self.sim
        ids = set(sim.vehicle.getIDList())
        row: dict[str, Any] = {"t_s": round(now - self.insert_time_s, 3)}
        for name, vid in (("ego", EGO), ("target", TARGET), ("attacker", ATTACKER)):
            if vid in ids:
                x, y = sim.vehicle.getPosition(vid)
                row.update({f"{name}_x": x, f"{name}_y": y, f"{name}_speed": sim.vehicle.getSpeed(vid),
                            f"{name}_lane": sim.vehicle.getLaneIndex(vid),
                            f"{name}_lat": sim.vehicle.getLateralLanePosition(vid),
                            f"{name}_odometer": sim.vehicle.getDistance(vid)})  # fmt: skip
            else:
                row.update({f"{name}_{k}": np.nan for k in ("x", "y", "speed", "lane", "lat", "odometer")})
        row["ego_accel_cmd"] = current.accel_mps2
        leader = sim.vehicle.getLeader(EGO, 150.0) if EGO in ids else None
        row["leader_gap"], row["leader_ttc"], row["leader_id"] = _ttc(sim, EGO, leader, ahead=True)
        follower = sim.vehicle.getFollower(EGO, 150.0) if EGO in ids else None
        row["follower_gap"], row["follower_ttc"], row["follower_id"] = _ttc(sim, EGO, follower, ahead=False)
        collisions = [c for c in sim.simulation.getCollisions() if EGO in (c.collider, c.victim)]
        row["collision"] = int(bool(collisions))
        row["collision_with"] = ";".join(sorted({c.victim if c.collider == EGO else c.collider for c in collisions}))
        self.step_rows.append(row)

    def _record_plan(self, now: float, result: Plan, agents: PredictedAgents, extra: dict[str, int]) -> None:
        row: dict[str, Any] = {
            "t_s": round(now - self.insert_time_s, 3), "accel_mps2": result.accel_mps2,
            "change_lane": int(result.change_lane), "worst_gap_m": result.worst_gap_m,
            "worst_agent": result.worst_agent or "", "emergency": int(result.emergency),
            "blocked_by": result.lane_change_blocked_by or "", "n_predicted": len(agents.ids),
        }  # fmt: skip
        row.update(extra)
        if TARGET in agents.ids:
            xy = agents.xy[agents.ids.index(TARGET)]
            for k in range(1, xy.shape[0]):
                row[f"pred_x{k}"], row[f"pred_y{k}"] = xy[k, 0], xy[k, 1]
        self.plan_rows.append(row)
        present = self.history.present
        ego = present.xy[present.ids.index(EGO)]
        near = np.linalg.norm(present.xy - ego, axis=1) < 80.0
        for i in np.flatnonzero(near):
            self.agent_rows.append({"t_s": row["t_s"], "id": present.ids[i], "x": present.xy[i, 0],
                                    "y": present.xy[i, 1], "yaw": present.yaw_rad[i],
                                    "length": present.size_m[i, 0], "width": present.size_m[i, 1]})  # fmt: skip

    def tables(self) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
        return pd.DataFrame(self.step_rows), pd.DataFrame(self.plan_rows), pd.DataFrame(self.agent_rows)

    def attacker_summary(self) -> dict[str, Any]:
        out = self.attacker.summary() if self.attacker is not None else {}
        out["trigger_path_error_m"] = self.trigger_error_m
        return out


def _ttc(sim: Any, ego: str, other: Any, ahead: bool) -> tuple[float, float, str]:
    """Bumper gap, time to collision (inf when not closing) and id of the leader or follower."""
    if not other or not other[0] or other[1] < -1e6:
        return math.inf, math.inf, ""
    vid, distance = other
    if ahead:
        gap = float(distance) + float(sim.vehicle.getMinGap(ego))
        closing = sim.vehicle.getSpeed(ego) - sim.vehicle.getSpeed(vid)
    else:
        gap = float(distance) + float(sim.vehicle.getMinGap(vid))
        closing = sim.vehicle.getSpeed(vid) - sim.vehicle.getSpeed(ego)
    ttc = gap / closing if closing > 1e-6 else math.inf
    return gap, max(ttc, 0.0), str(vid)
