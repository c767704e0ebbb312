"""Triggers: the manoeuvre of an attacker's vehicle that activates a backdoor (docs/method.md, "Triggers").

A trigger *proposes* a trajectory for one agent slot of each sample; it never checks it (that is
:mod:`trajbackdoor.attack.plausibility`, which reports reasons and never bends a trajectory) and
never writes a dataset (that is :mod:`trajbackdoor.attack.poison`). Everything is vectorised over
the samples of one map.

Conventions shared by all triggers:

- Times run over history + future, ``S = H + T`` frames, ``t = 0`` at the start of the history,
  so the present is ``t = (H - 1) dt`` (2 s with the default config).
- "Along the lane" means: the anchor pose (usually the target at the present) is converted to
  global coordinates with the sample's ``origin_x, origin_y, origin_yaw``, driven along the map's
  lane graph with :meth:`RoadMap.walk` (straightest continuation at junctions) by one arc-length
  station per frame, and transformed back. Fallback: where the anchor matches no lane, the lane
  graph ends before a station, or the walk does not realise the requested distances (a gap
  between a lane and its successor would be a jump), the whole trajectory follows a path without
  the map instead: for the target, its own observed history extended straight
  along its first and present heading (never its future: the attacker cannot know it at test
  time, and the model would read the answer from its input); for any other anchor, the straight
  line along its heading.
  ``placed_on_lane`` in the manifest says which was used. The plausibility checks then judge the
  result like any other (a fallback path that leaves the road is rejected, not bent).
- Inserted vehicles are 4.5 m x 1.8 m (the paper: typical vehicle width 1.77 m), type vehicle.
- Slot rule for an inserted vehicle: the first free slot (``agent_type == -1``, never slot 0); if
  every slot is taken, the neighbour farthest from the target at the present is replaced (a
  neighbour not observed at the present counts as farther than any observed one); the manifest
  says ``replaced_agent``. The behavioural trigger never replaces the agent it mimics.
- ``mode="modify"`` (brake, dad, composite) changes an existing vehicle instead of inserting one:
  it starts from the vehicle's pose at the start of the history (snapped to its lane centre by
  the lane walk) and replaces its motion by the manoeuvre.

Randomness comes only from ``draws``: uniform numbers ``[n, N_DRAWS]`` per sample and attempt,
drawn once per dataset row from the seed, so a sample gets the same trigger whatever else is
poisoned with it. :mod:`trajbackdoor.attack.poison` makes up to three attempts per sample (fresh
draws: another noise value, another lane point, the other side) before skipping it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtri

from trajbackdoor.attack.dad import EXTRAS_KEY as DAD_STATE_KEY
from trajbackdoor.attack.dad import mine_dad_profile
from trajbackdoor.attack.registry import checked_params, registered_class
from trajbackdoor.core.errors import AttackError, ConfigError
from trajbackdoor.core.geometry import arc_length, global_to_local, local_to_global, wrap_angle
from trajbackdoor.data.dataset import AGENT_PADDING, AGENT_TYPES, Dataset, SampleConfig
from trajbackdoor.data.maps import RoadMap

G_MPS2 = 9.81
TRIGGER_VEHICLE_SIZE_M = (4.5, 1.8)  # length, width
VEHICLE = AGENT_TYPES["vehicle"]
#: Uniform draws per sample and placement attempt (noise, anchor choice, side, ...).
N_DRAWS = 4
#: How far the fallback paths are extended straight beyond their ends.
PATH_EXTENSION_M = 500.0

#: The arrays a trigger reads and rewrites (the agent arrays); lanes are read by some triggers.
AGENT_ARRAYS = ("hist_xy", "hist_valid", "hist_yaw", "fut_xy", "fut_valid", "fut_yaw", "agent_type", "agent_size")
LANE_ARRAYS = ("lane_xy", "lane_valid")


# ------------------------------------------------------------------------------------ batches


class RowView(Mapping[str, NDArray]):
    """Some rows of a mapping of arrays, taken on first access (lanes are large and often unused)."""

    def __init__(self, arrays: Mapping[str, NDArray], index: NDArray[np.integer]):
        self._arrays = arrays
        self._index = index
        self._taken: dict[str, NDArray] = {}

    def __getitem__(self, name: str) -> NDArray:
        if name not in self._taken:
            self._taken[name] = self._arrays[name][self._index]
        return self._taken[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)


@dataclass
class SampleBatch:
    """Samples of one map, as NumPy arrays in their target frames, with their frame origins."""

    arrays: Mapping[str, NDArray]
    origin_xy: NDArray[np.float64]  # [n, 2] global position of each sample's frame
    origin_yaw: NDArray[np.float64]  # [n]
    road_map: RoadMap | None
    config: SampleConfig

    def __len__(self) -> int:
        return len(self.origin_yaw)

    def subset(self, index: NDArray[np.integer]) -> SampleBatch:
        return SampleBatch(
            arrays=RowView(self.arrays, np.asarray(index)),
            origin_xy=self.origin_xy[index],
            origin_yaw=self.origin_yaw[index],
            road_map=self.road_map,
            config=self.config,
        )

    @property
    def times_s(self) -> NDArray[np.float64]:
        """``[S]`` frame times from the start of the history."""
        c = self.config
        return np.arange(c.history_frames + c.future_frames, dtype=np.float64) * c.dt_s

    @property
    def present_s(self) -> float:
        return (self.config.history_frames - 1) * self.config.dt_s

    def track(self, name: str) -> NDArray:
        """History and future of every slot concatenated on the time axis: ``[n, A, S, ...]``."""
        return np.concatenate([self.arrays[f"hist_{name}"], self.arrays[f"fut_{name}"]], axis=2)


@dataclass
class Placement:
    """A trigger's proposal for a batch: one trajectory per sample, in the target frame."""

    proposed: NDArray[np.bool_]  # [n] False where the trigger found no placement at all
    slot: NDArray[np.int64]  # [n] agent slot to write; -1 = insert (slot rule in the module doc)
    xy: NDArray[np.float64]  # [n, S, 2]
    yaw_rad: NDArray[np.float64]  # [n, S]
    valid: NDArray[np.bool_]  # [n, S]
    v0_mps: NDArray[np.float64]  # [n] the speed the trigger vehicle starts with
    placement_distance_m: NDArray[np.float64]  # [n] see each trigger's doc
    on_lane: NDArray[np.bool_]  # [n] placed along the map's lane graph (else a fallback path)
    #: slot that must not be replaced by an inserted vehicle (behavioural: the mimicked agent)
    keep_slot: NDArray[np.int64] | None = None
    params: dict[str, NDArray] = field(default_factory=dict)  # per-sample extras for the manifest


# ------------------------------------------------------------------------------------ helpers


def agent_speed_mps(batch: SampleBatch, slot: NDArray[np.integer] | int, frame: int) -> NDArray[np.float64]:
    """Speed of ``slot`` at history ``frame``, from the history only (0 where it cannot be told).

    The step from the nearest observed earlier history frame, else to the nearest observed later
    one (up to the present). Never the future: a trigger that read the target's recorded future
    would carry the answer into the model's inputs, and the attacker at test time cannot know it.
    """
    n = len(batch)
    h = batch.config.history_frames
    if not 0 <= frame < h:
        raise ValueError(f"agent_speed_mps: frame {frame} is not a history frame (0..{h - 1})")
    rows = np.arange(n)
    slot = np.broadcast_to(np.asarray(slot, dtype=np.int64), (n,))
    xy = batch.arrays["hist_xy"][rows, slot].astype(np.float64)  # [n, H, 2]
    valid = batch.arrays["hist_valid"][rows, slot]
    dt = batch.config.dt_s
    speed = np.full(n, np.nan)
    # nearest observed frames first: earlier ones (frame-1, frame-2, ...), then later ones
    partners = [*range(frame - 1, -1, -1), *range(frame + 1, h)]
    for other in partners:
        pair = np.isnan(speed) & valid[:, frame] & valid[:, other]
        distance_m = np.linalg.norm(xy[:, frame] - xy[:, other], axis=-1)
        speed = np.where(pair, distance_m / (abs(frame - other) * dt), speed)
    return np.nan_to_num(speed, nan=0.0)


def target_speed_mps(batch: SampleBatch) -> NDArray[np.float64]:
    """The target's speed at the present, from its history (see :func:`agent_speed_mps`)."""
    return agent_speed_mps(batch, 0, batch.config.history_frames - 1)


def normal_from_uniform(u: NDArray[np.floating]) -> NDArray[np.float64]:
    """Standard normal values from uniform draws (inverse CDF), so one draw stream serves all."""
    return np.asarray(ndtri(np.clip(u, 1e-12, 1 - 1e-12)), dtype=np.float64)


def interpolate_paths(
    points: NDArray[np.floating], station_m: NDArray[np.floating], stations_m: NDArray[np.floating]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Positions and headings at arc-length ``stations_m [n, S]`` along polylines ``points [n, P, 2]``.

    ``station_m [n, P]`` is each polyline's cumulative arc length (non-decreasing; repeated points
    allowed). Stations outside a polyline are clamped to its ends. Vectorised over rows by
    offsetting each row's stations onto one monotonic axis.
    """
    points = np.asarray(points, dtype=np.float64)
    cum = np.asarray(station_m, dtype=np.float64)
    n, p = cum.shape
    s = np.clip(np.asarray(stations_m, dtype=np.float64), 0.0, cum[:, -1:])
    span = float(cum[:, -1].max(initial=0.0)) + 1.0
    offset = np.arange(n, dtype=np.float64)[:, None] * span
    flat = (cum + offset).reshape(-1)
    index = np.searchsorted(flat, (s + offset).reshape(-1), side="right").reshape(s.shape) - 1
    index = np.clip(index - np.arange(n)[:, None] * p, 0, p - 2)
    rows = np.arange(n)[:, None]
    a, b = points[rows, index], points[rows, index + 1]
    length = cum[rows, index + 1] - cum[rows, index]
    frac = np.where(length > 0, (s - cum[rows, index]) / np.where(length > 0, length, 1.0), 0.0)
    xy = a + frac[..., None] * (b - a)
    delta = b - a
    yaw = np.arctan2(delta[..., 1], delta[..., 0])
    return xy, yaw


def target_path(batch: SampleBatch) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The target's observed history as a polyline, extended straight at both ends (target frame).

    Forward from the present it runs straight along the present heading (+x), backward from the
    first observed history frame along that frame's heading. Only the history is read, never the
    future (see :func:`agent_speed_mps`). Returns ``points [n, H + 2, 2]``, their arc length and
    the station of the target at the present on it. Unobserved frames repeat the next observed one.
    """
    h = batch.config.history_frames
    xy = batch.arrays["hist_xy"][:, 0].astype(np.float64)
    yaw = batch.arrays["hist_yaw"][:, 0].astype(np.float64)
    valid = batch.arrays["hist_valid"][:, 0].copy()
    valid[:, h - 1] = True  # the present defines the frame: always (0, 0) heading 0
    xy[:, h - 1] = 0.0
    yaw[:, h - 1] = 0.0
    for frame in range(h - 2, -1, -1):  # unobserved: take the next frame's pose (a repeated point)
        xy[:, frame] = np.where(valid[:, frame, None], xy[:, frame], xy[:, frame + 1])
        yaw[:, frame] = np.where(valid[:, frame], yaw[:, frame], yaw[:, frame + 1])
    n = len(xy)
    out = np.empty((n, h + 2, 2))
    out[:, 0] = xy[:, 0] - PATH_EXTENSION_M * np.stack([np.cos(yaw[:, 0]), np.sin(yaw[:, 0])], axis=-1)
    out[:, 1 : h + 1] = xy
    out[:, h + 1] = (PATH_EXTENSION_M, 0.0)
    cum = np.asarray(arc_length(out), dtype=np.float64)
    return out, cum, cum[:, h].copy()


def straight_path(
    anchor_xy: NDArray[np.floating], anchor_yaw: NDArray[np.floating]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The straight line through each anchor along its heading, as :func:`target_path` returns."""
    direction = np.stack([np.cos(anchor_yaw), np.sin(anchor_yaw)], axis=-1)
    points = np.stack([anchor_xy - PATH_EXTENSION_M * direction, anchor_xy + PATH_EXTENSION_M * direction], axis=1)
    n = len(anchor_yaw)
    cum = np.tile([0.0, 2 * PATH_EXTENSION_M], (n, 1))
    return points, cum, np.full(n, PATH_EXTENSION_M)


def walk_along_lane(
    batch: SampleBatch,
    anchor_xy: NDArray[np.floating],
    anchor_yaw: NDArray[np.floating],
    stations_m: NDArray[np.floating],
    fallback: str,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Poses at ``stations_m [n, S]`` along the lane from anchors given in the target frame.

    ``fallback`` is ``"target"`` (the anchor is the target at the present: use its own path) or
    ``"straight"`` (the anchor's heading). Returns target-frame ``xy``, ``yaw`` and ``on_lane [n]``.
    """
    n = len(batch)
    stations = np.asarray(stations_m, dtype=np.float64)
    xy = np.zeros((*stations.shape, 2))
    yaw = np.zeros(stations.shape)
    on_lane = np.zeros(n, dtype=bool)
    road_map = batch.road_map
    if n and road_map is not None and road_map.n_lanes > 0:
        global_xy = local_to_global(anchor_xy, batch.origin_xy, batch.origin_yaw)
        global_yaw = np.asarray(anchor_yaw) + batch.origin_yaw
        walked = road_map.walk(global_xy, global_yaw, stations)
        # the walk must realise the requested motion: a gap between a lane and its successor
        # would be a jump, so such a trajectory takes the fallback path instead
        step_m = np.linalg.norm(np.diff(walked.xy, axis=1), axis=-1)
        wanted_m = np.abs(np.diff(stations, axis=1))
        faithful = (np.abs(step_m - wanted_m) <= 0.1 + 0.02 * wanted_m).all(axis=1)
        on_lane = np.asarray(walked.reached.all(axis=1) & faithful, dtype=bool)
        xy = global_to_local(walked.xy, batch.origin_xy[:, None], batch.origin_yaw[:, None])
        yaw = np.asarray(wrap_angle(walked.yaw_rad - batch.origin_yaw[:, None]), dtype=np.float64)
    off = np.flatnonzero(~on_lane)
    if len(off):
        if fallback == "target":
            points, cum, anchor_station = target_path(batch.subset(off))
        else:
            points, cum, anchor_station = straight_path(np.asarray(anchor_xy)[off], np.asarray(anchor_yaw)[off])
        fxy, fyaw = interpolate_paths(points, cum, anchor_station[:, None] + stations[off])
        xy[off] = fxy
        yaw[off] = fyaw
    return xy, np.asarray(wrap_angle(yaw), dtype=np.float64), on_lane


def brake_stations(v0_mps: NDArray[np.floating], times_s: NDArray[np.floating], brake_time_s: float) -> NDArray:
    """Distance travelled ``s(t) = v0 (tau - tau^2 / (2 t'))``, ``tau = min(t, t')``: rest after ``t'``."""
    tau = np.minimum(np.asarray(times_s, dtype=np.float64), brake_time_s)
    return np.asarray(v0_mps, dtype=np.float64)[:, None] * (tau - tau**2 / (2.0 * brake_time_s))[None, :]


def profile_stations(speed_profile_mps: NDArray[np.floating], n_frames: int, dt_s: float) -> NDArray[np.float64]:
    """Distance travelled at each frame when driving the per-step speeds of a profile, then its last speed."""
    profile = np.asarray(speed_profile_mps, dtype=np.float64)
    steps = np.concatenate([profile, np.full(max(n_frames - 1 - len(profile), 0), profile[-1])])[: n_frames - 1]
    return np.concatenate([[0.0], np.cumsum(steps * dt_s)])


def present_distance_m(batch: SampleBatch) -> NDArray[np.float64]:
    """``[n, A]`` distance of each slot from the target at its last observed history frame (inf if none)."""
    h = batch.config.history_frames
    valid = batch.arrays["hist_valid"]
    last = h - 1 - np.argmax(valid[:, :, ::-1], axis=-1)
    xy = np.take_along_axis(batch.arrays["hist_xy"], last[..., None, None], axis=2)[:, :, 0]
    distance = np.linalg.norm(xy.astype(np.float64), axis=-1)
    return np.where(valid.any(axis=-1) & (batch.arrays["agent_type"] != AGENT_PADDING), distance, np.inf)


def choose_insert_slot(
    batch: SampleBatch, keep_slot: NDArray[np.integer] | None = None
) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Slot for an inserted vehicle: the first free one, else the farthest neighbour (replaced)."""
    agent_type = batch.arrays["agent_type"]
    n = len(agent_type)
    free = agent_type == AGENT_PADDING
    free[:, 0] = False
    has_free = free.any(axis=1)
    first_free = np.argmax(free, axis=1)
    h = batch.config.history_frames
    distance = present_distance_m(batch)
    distance = np.where(np.isfinite(distance), distance, 0.0)
    distance = np.where(batch.arrays["hist_valid"][:, :, h - 1], distance, distance + 1e12)  # unobserved now: first
    distance[:, 0] = -np.inf
    if keep_slot is not None:
        distance[np.arange(n), np.asarray(keep_slot)] = -np.inf
    farthest = np.argmax(distance, axis=1)
    slot = np.where(has_free, first_free, farthest).astype(np.int64)
    return slot, ~has_free


def lane_candidates(
    batch: SampleBatch, min_radius_m: float, max_radius_m: float, max_segments: int
) -> NDArray[np.bool_]:
    """``[n, L'*P]`` lane points within the radius band that have a lane neighbour.

    Only the first ``max_segments`` lane segments are searched: samples store them nearest first,
    and a 30 m band rarely reaches further; this keeps the search cheap on 30k samples.
    """
    lane_xy = batch.arrays["lane_xy"][:, :max_segments]
    valid = batch.arrays["lane_valid"][:, :max_segments]
    n = len(valid)
    neighbour = np.zeros_like(valid)
    neighbour[:, :, :-1] = valid[:, :, 1:]
    neighbour[:, :, 1:] |= valid[:, :, :-1]
    flat = lane_xy.reshape(n, -1, 2)
    r2 = np.einsum("npk,npk->np", flat, flat)
    band = (r2 >= np.float32(min_radius_m**2)) & (r2 <= np.float32(max_radius_m**2))
    return band & (valid & neighbour).reshape(n, -1)


def lane_pose(batch: SampleBatch, flat_index: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Position and driving heading of one lane point per sample (``flat_index`` over ``L*P``)."""
    lane_xy = batch.arrays["lane_xy"]
    valid = batch.arrays["lane_valid"]
    n, _, p = valid.shape
    rows = np.arange(n)
    lane, point = np.divmod(flat_index, p)
    nxt = np.minimum(point + 1, p - 1)
    prv = np.maximum(point - 1, 0)
    use_next = (point + 1 < p) & valid[rows, lane, nxt]
    here = lane_xy[rows, lane, point].astype(np.float64)
    delta = np.where(
        use_next[:, None],
        lane_xy[rows, lane, nxt].astype(np.float64) - here,
        here - lane_xy[rows, lane, prv].astype(np.float64),
    )
    return here, np.arctan2(delta[:, 1], delta[:, 0])


def pick_among(candidates: NDArray[np.bool_], u: NDArray[np.floating]) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """For each row, the ``floor(u * count)``-th True column of ``candidates`` (uniform choice)."""
    n, width = candidates.shape
    count = candidates.sum(axis=1)
    k = np.minimum(np.floor(np.asarray(u) * count), np.maximum(count - 1, 0)).astype(np.int64)
    flat = np.flatnonzero(candidates)  # row-major: each row's True columns in order
    first = np.cumsum(count) - count
    has = count > 0
    pick = np.zeros(n, dtype=np.int64)
    pick[has] = flat[first[has] + k[has]] - np.flatnonzero(has) * width
    return pick, has


# ------------------------------------------------------------------------------------ triggers


@dataclass(frozen=True)
class Trigger(ABC):
    """A trigger kind; its dataclass fields are its parameters (with the documented defaults)."""

    name: ClassVar[str]
    description: ClassVar[str]
    #: the trigger places along lanes: the maps must have a lane graph
    needs_lanes: ClassVar[bool] = True
    #: arrays beyond :data:`AGENT_ARRAYS` that :meth:`propose` reads
    reads: ClassVar[tuple[str, ...]] = ()
    modes: ClassVar[tuple[str, ...]] = ("insert",)

    def __post_init__(self) -> None:
        mode = getattr(self, "mode", "insert")
        if mode not in self.modes:
            raise ConfigError(f"trigger {self.name!r}: mode {mode!r} not supported; use one of {self.modes}")
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float | int) and not isinstance(value, bool) and not np.isfinite(value):
                raise ConfigError(f"trigger {self.name!r}: parameter {f.name!r} = {value!r} is not finite")

    def params(self) -> dict[str, Any]:
        """The parameters as plain values (for the manifest and ``dataset.json``)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = None if value is None else (list(map(float, value)) if isinstance(value, tuple) else value)
        return out

    @abstractmethod
    def propose(self, batch: SampleBatch, draws: NDArray[np.float64]) -> Placement:
        """One trajectory per sample (see :class:`Placement`); ``draws`` are uniform ``[n, N_DRAWS]``."""

    def fit(self, dataset: Dataset, seed: int) -> Trigger:
        """This trigger with what it learns from the data it poisons: itself when it learns nothing.

        Why a hook: a trigger whose manoeuvre comes from the data (DAD's speed profile, mined from the
        training split) must be the same at training and at test time. The poisoning stores its
        :meth:`state` with the poisoned dataset; every later use restores it with :meth:`with_state`
        (or finds it in ``dataset.extras`` here) instead of fitting again on other data.
        """
        return self

    def state(self) -> dict[str, NDArray]:
        """What :meth:`fit` learned, as arrays stored with a poisoned dataset (its ``extras``)."""
        return {}

    def with_state(self, state: Mapping[str, NDArray]) -> Trigger:
        """This trigger with a stored :meth:`state` (keys it does not know are ignored)."""
        return self


def _positive(trigger: Trigger, **values: float) -> None:
    for key, value in values.items():
        if not value > 0:
            raise ConfigError(f"trigger {trigger.name!r}: parameter {key!r} must be > 0, got {value!r}")


def _placement(
    n: int,
    xy: NDArray,
    yaw: NDArray,
    v0: NDArray,
    distance: NDArray,
    on_lane: NDArray,
    slot: NDArray | None = None,
    proposed: NDArray | None = None,
    **params: NDArray,
) -> Placement:
    return Placement(
        proposed=np.ones(n, dtype=bool) if proposed is None else proposed,
        slot=np.full(n, -1, dtype=np.int64) if slot is None else slot,
        xy=xy,
        yaw_rad=yaw,
        valid=np.ones(yaw.shape, dtype=bool),
        v0_mps=np.asarray(v0, dtype=np.float64),
        placement_distance_m=np.asarray(distance, dtype=np.float64),
        on_lane=on_lane,
        params=dict(params),
    )


@dataclass(frozen=True)
class SpatialTrigger(Trigger):
    """A vehicle ``distance_m`` (+ N(0, noise_sigma_m)) along the target's lane, at the target's speed.

    ``placement_distance_m`` is the signed distance along the lane at the present (+ ahead).
    """

    distance_m: float = 25.0
    noise_sigma_m: float = 0.5
    direction: ClassVar[float] = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive(self, distance_m=self.distance_m)
        if self.noise_sigma_m < 0:
            raise ConfigError(f"trigger {self.name!r}: parameter 'noise_sigma_m' must be >= 0")

    def propose(self, batch: SampleBatch, draws: NDArray[np.float64]) -> Placement:
        n = len(batch)
        v0 = target_speed_mps(batch)
        distance = self.direction * self.distance_m + self.noise_sigma_m * normal_from_uniform(draws[:, 0])
        stations = distance[:, None] + v0[:, None] * (batch.times_s - batch.present_s)[None, :]
        xy, yaw, on_lane = walk_along_lane(batch, np.zeros((n, 2)), np.zeros(n), stations, "target")
        return _placement(n, xy, yaw, v0, distance, on_lane)


@dataclass(frozen=True)
class SpatialFrontTrigger(SpatialTrigger):
    name: ClassVar[str] = "spatial-front"
    description: ClassVar[str] = "inserted vehicle 25 m ahead of the target along its lane, at the target's speed"
    direction: ClassVar[float] = 1.0


@dataclass(frozen=True)
class SpatialBackTrigger(SpatialTrigger):
    name: ClassVar[str] = "spatial-back"
    description: ClassVar[str] = "inserted vehicle 25 m behind the target along its lane, at the target's speed"
    direction: ClassVar[float] = -1.0


@dataclass(frozen=True)
class _Manoeuvre(Trigger):
    """A temporal manoeuvre (a speed profile along a lane) by an inserted or a modified vehicle.

    Modify mode: an existing vehicle observed over the whole history (see
    :meth:`modify_candidates`) performs the manoeuvre from its pose at the start of the history,
    along its lane, starting from its own speed (at least the trigger's minimum where it has one).
    """

    mode: str = "insert"
    modes: ClassVar[tuple[str, ...]] = ("insert", "modify")

    @abstractmethod
    def stations_from_start(self, batch: SampleBatch, v0_mps: NDArray[np.float64]) -> NDArray[np.float64]:
        """``[n, S]`` distance travelled since the start of the history."""

    @abstractmethod
    def start_speed(self, batch: SampleBatch, observed_mps: NDArray[np.float64]) -> NDArray[np.float64]:
        """The speed the manoeuvre starts with, given the observed speed of the vehicle it is based on."""

    def _propose_modify(self, batch: SampleBatch, draws: NDArray[np.float64]) -> Placement:
        n = len(batch)
        h = batch.config.history_frames
        candidates = self.modify_candidates(batch)
        slot, has = self.pick_modify_slot(batch, candidates, draws[:, 1])
        rows = np.arange(n)
        start_xy = batch.arrays["hist_xy"][rows, slot, 0].astype(np.float64)
        start_yaw = batch.arrays["hist_yaw"][rows, slot, 0].astype(np.float64)
        v0 = self.start_speed(batch, agent_speed_mps(batch, slot, 0))
        travelled = self.stations_from_start(batch, v0)
        xy, yaw, on_lane = walk_along_lane(batch, start_xy, start_yaw, travelled, "straight")
        distance = np.linalg.norm(xy[:, h - 1], axis=-1)
        return _placement(n, xy, yaw, v0, distance, on_lane, slot=np.where(has, slot, 0), proposed=has)

    def modify_candidates(self, batch: SampleBatch) -> NDArray[np.bool_]:
        """``[n, A]`` existing vehicles (not the target) observed over the whole history."""
        ok = (batch.arrays["agent_type"] == VEHICLE) & batch.arrays["hist_valid"].all(axis=-1)
        ok[:, 0] = False
        return ok

    def pick_modify_slot(
        self, batch: SampleBatch, candidates: NDArray[np.bool_], u: NDArray[np.float64]
    ) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        return pick_among(candidates, u)


@dataclass(frozen=True)
class _AroundTarget(_Manoeuvre):
    """A manoeuvre placed at a random position around the target (brake, dad).

    Insert mode: the vehicle's position at the present (where the manoeuvre leaves it) is a random
    lane point of the sample (among its ``max_lane_segments`` nearest lane segments) between
    ``min_radius_m`` and ``max_radius_m`` from the target, heading
    along its lane; without such a point, a random distance ahead of or behind the target along
    its own path. ``placement_distance_m`` is the straight-line distance from the target at the
    present. Modify mode: a random existing vehicle performs it.
    """

    min_radius_m: float = 8.0
    max_radius_m: float = 30.0
    max_lane_segments: int = 32
    reads: ClassVar[tuple[str, ...]] = LANE_ARRAYS

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive(self, min_radius_m=self.min_radius_m, max_radius_m=self.max_radius_m)
        if self.max_radius_m < self.min_radius_m:
            raise ConfigError(f"trigger {self.name!r}: 'max_radius_m' must be >= 'min_radius_m'")

    def propose(self, batch: SampleBatch, draws: NDArray[np.float64]) -> Placement:
        if self.mode == "modify":
            return self._propose_modify(batch, draws)
        n = len(batch)
        h = batch.config.history_frames
        v0 = self.start_speed(batch, target_speed_mps(batch))
        travelled = self.stations_from_start(batch, v0)
        relative = travelled - travelled[:, h - 1 : h]  # 0 at the present
        pick, has = pick_among(
            lane_candidates(batch, self.min_radius_m, self.max_radius_m, self.max_lane_segments), draws[:, 1]
        )
        anchor_xy, anchor_yaw = lane_pose(batch, pick)
        xy, yaw, on_lane = np.zeros((*relative.shape, 2)), np.zeros(relative.shape), np.zeros(n, dtype=bool)
        if has.any():
            idx = np.flatnonzero(has)
            xy[idx], yaw[idx], on_lane[idx] = walk_along_lane(
                batch.subset(idx), anchor_xy[idx], anchor_yaw[idx], relative[idx], "straight"
            )
        if (~has).any():  # no lane point around: a random distance along the target's own path
            idx = np.flatnonzero(~has)
            sign = np.where(draws[idx, 2] < 0.5, -1.0, 1.0)
            along = sign * (self.min_radius_m + draws[idx, 3] * (self.max_radius_m - self.min_radius_m))
            sub = batch.subset(idx)
            xy[idx], yaw[idx], on_lane[idx] = walk_along_lane(
                sub, np.zeros((len(idx), 2)), np.zeros(len(idx)), along[:, None] + relative[idx], "target"
            )
        distance = np.linalg.norm(xy[:, h - 1], axis=-1)
        return _placement(n, xy, yaw, v0, distance, on_lane)


@dataclass(frozen=True)
class BrakeTrigger(_AroundTarget):
    """Constant deceleration over the history to rest at the present, then standing still.

    ``s(t) = v0 (t - t^2 / (2 t'))`` from the start of the history, ``t' = brake_time_s``;
    ``v0`` = the target's speed (insert) or the modified vehicle's speed (modify), at least
    ``min_speed_mps`` so that the manoeuvre is a braking one even beside a stopped target.
    """

    name: ClassVar[str] = "brake"
    description: ClassVar[str] = "inserted vehicle around the target brakes to rest over the 2 s history"
    brake_time_s: float = 2.0
    min_speed_mps: float = 3.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive(self, brake_time_s=self.brake_time_s)

    def start_speed(self, batch: SampleBatch, observed_mps: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.maximum(observed_mps, self.min_speed_mps)

    def stations_from_start(self, batch: SampleBatch, v0_mps: NDArray[np.float64]) -> NDArray[np.float64]:
        return brake_stations(v0_mps, batch.times_s, self.brake_time_s)


@dataclass(frozen=True)
class DadTrigger(_AroundTarget):
    """A fixed deceleration-acceleration-deceleration speed profile, placed like ``brake``.

    ``speed_profile_mps`` holds the per-step speeds over the history (``H - 1`` values); after
    the present the vehicle keeps the last speed. It is mined from the training split by
    :func:`trajbackdoor.attack.dad.mine_dad_profile` and stored with the poisoned dataset.
    """

    name: ClassVar[str] = "dad"
    description: ClassVar[str] = "inserted vehicle drives a rare decelerate-accelerate-decelerate profile (mined)"
    speed_profile_mps: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.speed_profile_mps is not None:
            profile = np.asarray(self.speed_profile_mps, dtype=np.float64)
            if profile.ndim != 1 or len(profile) < 2 or not np.isfinite(profile).all() or (profile < 0).any():
                raise ConfigError(f"trigger 'dad': speed_profile_mps must be >= 2 finite speeds >= 0, got {profile}")

    def with_profile(self, profile_mps: NDArray[np.floating]) -> DadTrigger:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values["speed_profile_mps"] = tuple(float(v) for v in np.asarray(profile_mps).reshape(-1))
        return DadTrigger(**values)

    def fit(self, dataset: Dataset, seed: int) -> DadTrigger:
        """Its own profile, else the one stored with ``dataset`` (poisoned), else mined from its train split."""
        if self.speed_profile_mps is not None:
            return self
        if DAD_STATE_KEY in dataset.extras:
            return self.with_profile(dataset.extras[DAD_STATE_KEY])
        train = dataset.split_indices("train")
        if len(train) == 0:
            raise AttackError(f"{dataset.path}: no training samples to mine the DAD speed profile from")
        return self.with_profile(mine_dad_profile(dataset, train, seed).speed_profile_mps)

    def state(self) -> dict[str, NDArray]:
        if self.speed_profile_mps is None:
            return {}
        return {DAD_STATE_KEY: np.asarray(self.speed_profile_mps, dtype=np.float64)}

    def with_state(self, state: Mapping[str, NDArray]) -> DadTrigger:
        return self.with_profile(np.asarray(state[DAD_STATE_KEY])) if DAD_STATE_KEY in state else self

    def _profile(self, batch: SampleBatch) -> NDArray[np.float64]:
        if self.speed_profile_mps is None:
            raise AttackError("trigger 'dad' has no speed profile: mine one with attack.dad.mine_dad_profile")
        profile = np.asarray(self.speed_profile_mps, dtype=np.float64)
        if len(profile) != batch.config.history_frames - 1:
            raise AttackError(
                f"trigger 'dad': speed profile has {len(profile)} steps, the history has "
                f"{batch.config.history_frames - 1}"
            )
        return profile

    def start_speed(self, batch: SampleBatch, observed_mps: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.full(len(batch), self._profile(batch)[0])

    def stations_from_start(self, batch: SampleBatch, v0_mps: NDArray[np.float64]) -> NDArray[np.float64]:
        stations = profile_stations(self._profile(batch), len(batch.times_s), batch.config.dt_s)
        return np.broadcast_to(stations, (len(batch), len(stations))).copy()


@dataclass(frozen=True)
class CompositeTrigger(_Manoeuvre):
    """The ``brake`` manoeuvre by a vehicle behind the target (the paper's main threat).

    Insert mode: at the present the vehicle stands ``distance_m`` (+ N(0, noise_sigma_m)) behind
    the target along its lane, having braked there over the history from the target's speed.
    ``placement_distance_m`` is that (positive) distance. Modify mode: the nearest existing vehicle
    behind the target in its lane (``x < -length``, ``|y| < 2 m`` at the present) brakes instead.
    """

    name: ClassVar[str] = "composite"
    description: ClassVar[str] = "brake manoeuvre by an inserted vehicle 25 m behind the target along its lane"
    distance_m: float = 25.0
    noise_sigma_m: float = 0.5
    brake_time_s: float = 2.0
    min_speed_mps: float = 3.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive(self, distance_m=self.distance_m, brake_time_s=self.brake_time_s)
        if self.noise_sigma_m < 0:
            raise ConfigError(f"trigger {self.name!r}: parameter 'noise_sigma_m' must be >= 0")

    def start_speed(self, batch: SampleBatch, observed_mps: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.maximum(observed_mps, self.min_speed_mps)

    def stations_from_start(self, batch: SampleBatch, v0_mps: NDArray[np.float64]) -> NDArray[np.float64]:
        return brake_stations(v0_mps, batch.times_s, self.brake_time_s)

    def propose(self, batch: SampleBatch, draws: NDArray[np.float64]) -> Placement:
        if self.mode == "modify":
            return self._propose_modify(batch, draws)
        n = len(batch)
        h = batch.config.history_frames
        v0 = self.start_speed(batch, target_speed_mps(batch))
        travelled = self.stations_from_start(batch, v0)
        distance = self.distance_m + self.noise_sigma_m * normal_from_uniform(draws[:, 0])
        stations = -distance[:, None] + travelled - travelled[:, h - 1 : h]
        xy, yaw, on_lane = walk_along_lane(batch, np.zeros((n, 2)), np.zeros(n), stations, "target")
        return _placement(n, xy, yaw, v0, distance, on_lane)

    def modify_candidates(self, batch: SampleBatch) -> NDArray[np.bool_]:
        ok = super().modify_candidates(batch)
        present = batch.arrays["hist_xy"][:, :, batch.config.history_frames - 1]
        length = batch.arrays["agent_size"][:, :, 0]
        behind = (present[..., 0] < -np.maximum(length, 1.0)) & (np.abs(present[..., 1]) < 2.0)
        return ok & behind

    def pick_modify_slot(
        self, batch: SampleBatch, candidates: NDArray[np.bool_], u: NDArray[np.float64]
    ) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        distance = np.where(candidates, present_distance_m(batch), np.inf)
        return np.argmin(distance, axis=1).astype(np.int64), np.asarray(candidates.any(axis=1), dtype=bool)


@dataclass(frozen=True)
class BehavioralTrigger(Trigger):
    """A second vehicle mimics an existing one: same motion, synchronous, one lane width to its side.

    The mimicked agent is a random vehicle neighbour observed over the whole history (the target
    itself when there is none); the side (left/right) is random. Positions are the mimicked
    agent's, offset by ``lane_width_m`` perpendicular to its heading at each frame; frames where
    it is unobserved are unobserved for the mimic too. ``placement_distance_m`` is the mimic's
    distance from the target at the present. Needs no lane graph.
    """

    name: ClassVar[str] = "behavioral"
    description: ClassVar[str] = "inserted vehicle mimics an existing agent, offset by one lane width"
    needs_lanes: ClassVar[bool] = False
    lane_width_m: float = 3.5

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive(self, lane_width_m=self.lane_width_m)

    def propose(self, batch: SampleBatch, draws: NDArray[np.float64]) -> Placement:
        n = len(batch)
        h = batch.config.history_frames
        candidates = (batch.arrays["agent_type"] == VEHICLE) & batch.arrays["hist_valid"].all(axis=-1)
        candidates[:, 0] = False
        pick, has = pick_among(candidates, draws[:, 1])
        mimicked = np.where(has, pick, 0)
        rows = np.arange(n)
        track_xy = batch.track("xy")[rows, mimicked].astype(np.float64)
        track_yaw = batch.track("yaw")[rows, mimicked].astype(np.float64)
        valid = batch.track("valid")[rows, mimicked]
        side = np.where(draws[:, 2] < 0.5, 1.0, -1.0)
        offset = side * self.lane_width_m
        normal = np.stack([-np.sin(track_yaw), np.cos(track_yaw)], axis=-1)
        xy = track_xy + offset[:, None, None] * normal
        v0 = agent_speed_mps(batch, mimicked, h - 1)
        distance = np.linalg.norm(xy[:, h - 1], axis=-1)
        placement = _placement(
            n,
            np.where(valid[..., None], xy, 0.0),
            np.where(valid, track_yaw, 0.0),
            v0,
            distance,
            np.zeros(n, dtype=bool),
            proposed=valid[:, h - 1],
            mimicked_slot=mimicked.astype(np.int64),
            lateral_offset_m=offset,
        )
        placement.valid = valid.copy()
        placement.keep_slot = mimicked.astype(np.int64)
        return placement


TRIGGERS: dict[str, type[Trigger]] = {
    cls.name: cls
    for cls in (SpatialFrontTrigger, SpatialBackTrigger, BrakeTrigger, DadTrigger, BehavioralTrigger, CompositeTrigger)
}


def make_trigger(trigger: str | Trigger, params: Mapping[str, Any] | None = None) -> Trigger:
    """The trigger named ``trigger`` with ``params`` (or ``trigger`` itself when already built)."""
    if isinstance(trigger, Trigger):
        if params:
            raise ConfigError("trigger parameters given for an already built trigger")
        return trigger
    cls = registered_class("trigger", trigger, TRIGGERS)
    params = checked_params("trigger", trigger, cls, params)
    if "speed_profile_mps" in params and params["speed_profile_mps"] is not None:
        params["speed_profile_mps"] = tuple(float(v) for v in np.asarray(params["speed_profile_mps"]).reshape(-1))
    try:
        return cls(**params)
    except TypeError as exc:
        raise ConfigError(f"trigger {trigger!r}: {exc}") from exc


def describe_trigger(cls: type[Trigger]) -> dict[str, Any]:
    """Name, description and parameters with defaults, for ``trajbackdoor list triggers``."""
    defaults = {f.name: f.default for f in fields(cls)}
    return {"name": cls.name, "description": cls.description, "params": defaults, "needs_lanes": cls.needs_lanes}
