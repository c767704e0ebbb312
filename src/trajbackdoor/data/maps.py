"""Road maps in global coordinates: a lane graph and the drivable area, with vectorised queries.

A :class:`RoadMap` holds lane centrelines (points in driving order) with their successors and
predecessors, and the drivable area as polygons. It answers, for many points or poses at once:

- :meth:`RoadMap.on_road` -- is a point on the drivable area?
- :meth:`RoadMap.project` -- which lane does a pose drive on, and how far along it?
- :meth:`RoadMap.walk` -- where do I end up after driving ``d`` metres forward (``d > 0``) or
  backward (``d < 0``) along the lane graph from a pose? (places triggers 25 m ahead or behind)
- :meth:`RoadMap.segments` -- lanes cut into fixed-length pieces of evenly spaced points, the
  unit the samples store.

Maps are stored once per map as ``.npz`` files without pickles.
"""

from __future__ import annotations

import functools
import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from trajbackdoor.core.errors import DataError
from trajbackdoor.core.geometry import arc_length, polyline_headings, resample_polyline, wrap_angle

MAP_FORMAT_VERSION = 1
#: Lane points closer than this to a pose's heading count as "the same direction" in projections.
MAX_PROJECTION_HEADING_ERROR_RAD = np.deg2rad(60.0)


@dataclass(frozen=True)
class WalkResult:
    """Poses reached by :meth:`RoadMap.walk`, shaped like the requested distances."""

    xy: NDArray[np.float64]
    yaw_rad: NDArray[np.float64]
    lane_index: NDArray[np.int64]
    #: False where the lane graph ended before the distance was covered (the pose is clamped to
    #: the last lane end) or where the start pose matched no lane.
    reached: NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class LaneSegments:
    """Lanes cut into pieces of ``points`` evenly spaced points (global coordinates)."""

    xy: NDArray[np.float64]  # [S, P, 2]
    valid: NDArray[np.bool_]  # [S, P]
    lane_index: NDArray[np.int64]  # [S]

    def __len__(self) -> int:
        return len(self.xy)

    @functools.cached_property
    def x_padded(self) -> NDArray[np.float64]:
        """x of every point, +inf where invalid (so distance minima skip padding)."""
        return np.where(self.valid, self.xy[..., 0], np.inf)

    @functools.cached_property
    def y_padded(self) -> NDArray[np.float64]:
        return np.where(self.valid, self.xy[..., 1], np.inf)


@dataclass(frozen=True, eq=False)
class RoadMap:
    """A map's lane graph and drivable area, in global coordinates (metres)."""

    map_id: str
    lane_points: NDArray[np.float64]  # [Q, 2], all lanes' centreline points concatenated
    lane_offsets: NDArray[np.int64]  # [n_lanes + 1], lane i = points[offsets[i]:offsets[i+1]]
    lane_ids: NDArray[np.str_]  # [n_lanes]
    successor_offsets: NDArray[np.int64]  # CSR over lanes
    successors: NDArray[np.int64]
    predecessor_offsets: NDArray[np.int64]
    predecessors: NDArray[np.int64]
    polygon_points: NDArray[np.float64]  # [R, 2], drivable-area rings concatenated
    ring_offsets: NDArray[np.int64]  # [n_rings + 1]
    polygon_ring_offsets: NDArray[np.int64]  # [n_polygons + 1]; first ring = shell, rest = holes
    _cache: dict[str, object] = field(default_factory=dict, repr=False, compare=False)

    # ---------------------------------------------------------------- construction

    @classmethod
    def from_lanes(
        cls,
        map_id: str,
        centerlines: Sequence[NDArray[np.floating]],
        lane_ids: Sequence[str],
        successors: Sequence[Sequence[int]],
        drivable_area: shapely.Geometry | Sequence[shapely.Geometry],
        resample_spacing_m: float | None = 1.0,
    ) -> RoadMap:
        """Build a map from centrelines (driving order), successor lists (lane indices) and polygons.

        Centrelines are resampled at ``resample_spacing_m`` (``None`` keeps their points).
        Lanes with fewer than two distinct points are refused.
        """
        if not (len(centerlines) == len(lane_ids) == len(successors)):
            raise DataError(
                f"map {map_id!r}: {len(centerlines)} centerlines, {len(lane_ids)} lane ids and "
                f"{len(successors)} successor lists must have the same length"
            )
        points_per_lane = []
        for lane_id, line in zip(lane_ids, centerlines, strict=True):
            line = np.asarray(line, dtype=np.float64)[:, :2]
            if not np.isfinite(line).all():
                raise DataError(f"map {map_id!r}: lane {lane_id!r} has non-finite points")
            if resample_spacing_m is not None:
                line = resample_polyline(line, resample_spacing_m)
            if len(line) < 2:
                raise DataError(f"map {map_id!r}: lane {lane_id!r} has fewer than 2 distinct points")
            points_per_lane.append(line)
        n_lanes = len(points_per_lane)
        offsets = np.zeros(n_lanes + 1, dtype=np.int64)
        offsets[1:] = np.cumsum([len(p) for p in points_per_lane])
        succ_lists = [sorted({int(s) for s in succ}) for succ in successors]
        for lane, succ in enumerate(succ_lists):
            bad = [s for s in succ if not 0 <= s < n_lanes]
            if bad:
                raise DataError(f"map {map_id!r}: lane {lane_ids[lane]!r} has unknown successor {bad[0]}")
        pred_lists: list[list[int]] = [[] for _ in range(n_lanes)]
        for lane, succ in enumerate(succ_lists):
            for s in succ:
                pred_lists[s].append(lane)
        succ_offsets, succ_flat = _to_csr(succ_lists)
        pred_offsets, pred_flat = _to_csr(pred_lists)
        poly_points, ring_offsets, poly_ring_offsets = _polygons_to_arrays(drivable_area)
        return cls(
            map_id=map_id,
            lane_points=np.concatenate(points_per_lane) if points_per_lane else np.zeros((0, 2)),
            lane_offsets=offsets,
            lane_ids=np.asarray(list(lane_ids), dtype=np.str_),
            successor_offsets=succ_offsets,
            successors=succ_flat,
            predecessor_offsets=pred_offsets,
            predecessors=pred_flat,
            polygon_points=poly_points,
            ring_offsets=ring_offsets,
            polygon_ring_offsets=poly_ring_offsets,
        )

    # ---------------------------------------------------------------- storage

    def save(self, path: str | Path) -> None:
        """Write the map to ``path`` (``.npz``), atomically."""
        path = Path(path)
        tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
        with open(tmp, "wb") as f:
            np.savez(
                f,
                format_version=np.int64(MAP_FORMAT_VERSION),
                map_id=np.str_(self.map_id),
                lane_points=self.lane_points,
                lane_offsets=self.lane_offsets,
                lane_ids=self.lane_ids,
                successor_offsets=self.successor_offsets,
                successors=self.successors,
                predecessor_offsets=self.predecessor_offsets,
                predecessors=self.predecessors,
                polygon_points=self.polygon_points,
                ring_offsets=self.ring_offsets,
                polygon_ring_offsets=self.polygon_ring_offsets,
            )
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | Path) -> RoadMap:
        """Read a map written by :meth:`save`; a corrupt or incomplete file raises :class:`DataError`."""
        path = Path(path)
        fields = [
            "lane_points", "lane_offsets", "lane_ids", "successor_offsets", "successors",
            "predecessor_offsets", "predecessors", "polygon_points", "ring_offsets",
            "polygon_ring_offsets",
        ]  # fmt: skip
        try:
            with np.load(path, allow_pickle=False) as npz:
                missing = [name for name in ["format_version", "map_id", *fields] if name not in npz]
                if missing:
                    raise DataError(f"{path}: map file lacks field {missing[0]!r}")
                version = int(npz["format_version"])
                if version != MAP_FORMAT_VERSION:
                    raise DataError(f"{path}: map format_version {version}, expected {MAP_FORMAT_VERSION}")
                values = {name: npz[name] for name in fields}
                map_id = str(npz["map_id"])
        except DataError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:  # a truncated .npz is a bad zip
            raise DataError(f"{path}: cannot read map file ({exc})") from exc
        road_map = cls(map_id=map_id, **values)
        road_map.validate(str(path))
        return road_map

    def validate(self, where: str) -> None:
        """Check the CSR structure and finiteness; raise :class:`DataError` naming the field."""
        n_lanes = len(self.lane_ids)
        checks = {
            "lane_offsets": len(self.lane_offsets) == n_lanes + 1
            and (len(self.lane_offsets) == 0 or self.lane_offsets[-1] == len(self.lane_points)),
            "successor_offsets": len(self.successor_offsets) == n_lanes + 1,
            "predecessor_offsets": len(self.predecessor_offsets) == n_lanes + 1,
            "successors": bool(((self.successors >= 0) & (self.successors < n_lanes)).all()),
            "predecessors": bool(((self.predecessors >= 0) & (self.predecessors < n_lanes)).all()),
            "lane_points": bool(np.isfinite(self.lane_points).all()),
            "polygon_points": bool(np.isfinite(self.polygon_points).all()),
        }
        for name, ok in checks.items():
            if not ok:
                raise DataError(f"{where}: map {self.map_id!r} has an inconsistent field {name!r}")

    # ---------------------------------------------------------------- basic accessors

    @property
    def n_lanes(self) -> int:
        return len(self.lane_ids)

    def lane(self, index: int) -> NDArray[np.float64]:
        """Centreline points of lane ``index`` in driving order."""
        return self.lane_points[self.lane_offsets[index] : self.lane_offsets[index + 1]]

    def lane_successors(self, index: int) -> NDArray[np.int64]:
        return self.successors[self.successor_offsets[index] : self.successor_offsets[index + 1]]

    def lane_predecessors(self, index: int) -> NDArray[np.int64]:
        return self.predecessors[self.predecessor_offsets[index] : self.predecessor_offsets[index + 1]]

    def drivable_polygons(self) -> list[shapely.Polygon]:
        """The drivable area as shapely polygons."""
        polygons = []
        for p in range(len(self.polygon_ring_offsets) - 1):
            rings = [
                self.polygon_points[self.ring_offsets[r] : self.ring_offsets[r + 1]]
                for r in range(self.polygon_ring_offsets[p], self.polygon_ring_offsets[p + 1])
            ]
            polygons.append(shapely.Polygon(rings[0], rings[1:]))
        return polygons

    @property
    def drivable_area(self) -> shapely.Geometry:
        """Union of the drivable polygons, prepared for fast point queries."""
        if "drivable" not in self._cache:
            area = shapely.union_all(self.drivable_polygons()) if len(self.polygon_ring_offsets) > 1 else None
            if area is None:
                area = shapely.Polygon()
            shapely.prepare(area)
            self._cache["drivable"] = area
        return self._cache["drivable"]

    @property
    def has_drivable_area(self) -> bool:
        return len(self.polygon_ring_offsets) > 1

    # ---------------------------------------------------------------- queries

    def on_road(self, xy: NDArray[np.floating], tolerance_m: float = 0.0) -> NDArray[np.bool_]:
        """Whether each point ``[..., 2]`` lies on the drivable area (within ``tolerance_m``)."""
        xy = np.asarray(xy, dtype=np.float64)
        flat = xy.reshape(-1, 2)
        area = self.drivable_area
        if tolerance_m > 0:
            key = f"drivable+{tolerance_m}"
            if key not in self._cache:
                grown = shapely.buffer(area, tolerance_m)
                shapely.prepare(grown)
                self._cache[key] = grown
            area = self._cache[key]
        inside = shapely.intersects_xy(area, flat[:, 0], flat[:, 1])
        return np.asarray(inside, dtype=bool).reshape(xy.shape[:-1])

    @functools.cached_property
    def _lane_geometry(self) -> dict[str, NDArray]:
        """Per-point lane index, station along its lane, heading; per-lane length; global stations."""
        counts = np.diff(self.lane_offsets)
        point_lane = np.repeat(np.arange(self.n_lanes), counts)
        station = np.zeros(len(self.lane_points))
        yaw = np.zeros(len(self.lane_points))
        length = np.zeros(self.n_lanes)
        for lane in range(self.n_lanes):
            start, stop = self.lane_offsets[lane], self.lane_offsets[lane + 1]
            points = self.lane_points[start:stop]
            station[start:stop] = arc_length(points)
            yaw[start:stop] = polyline_headings(points)
            length[lane] = station[stop - 1]
        # one monotonic axis over all lanes (a 1 m gap between lanes) for vectorised interpolation
        lane_base = np.concatenate([[0.0], np.cumsum(length + 1.0)[:-1]]) if self.n_lanes else np.zeros(0)
        global_station = lane_base[point_lane] + station
        return {
            "point_lane": point_lane,
            "station": station,
            "yaw": yaw,
            "length": length,
            "lane_base": lane_base,
            "global_station": global_station,
            "straight_successor": self._straightest(self.successor_offsets, self.successors, yaw, True),
            "straight_predecessor": self._straightest(self.predecessor_offsets, self.predecessors, yaw, False),
        }

    def _straightest(
        self,
        offsets: NDArray[np.int64],
        neighbours: NDArray[np.int64],
        point_yaw: NDArray[np.float64],
        forward: bool,
    ) -> NDArray[np.int64]:
        """For each lane, the successor (or predecessor) that continues most straight; -1 if none."""
        start_yaw = point_yaw[self.lane_offsets[:-1]]
        end_yaw = point_yaw[self.lane_offsets[1:] - 1]
        best = np.full(self.n_lanes, -1, dtype=np.int64)
        for lane in range(self.n_lanes):
            options = neighbours[offsets[lane] : offsets[lane + 1]]
            if len(options) == 0:
                continue
            if forward:
                turn = np.abs(wrap_angle(start_yaw[options] - end_yaw[lane]))
            else:
                turn = np.abs(wrap_angle(start_yaw[lane] - end_yaw[options]))
            best[lane] = options[int(np.argmin(turn))]
        return best

    @functools.cached_property
    def _point_tree(self) -> cKDTree:
        return cKDTree(self.lane_points)

    def project(
        self, xy: NDArray[np.floating], yaw_rad: NDArray[np.floating], max_distance_m: float = 5.0
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        """Match poses ``[N, 2]``, ``[N]`` to lanes: (lane index, station m, distance m).

        The match is the nearest lane point whose heading differs from the pose's by less than
        60 degrees and that lies within ``max_distance_m``; lane index -1 where none does.
        """
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        yaw_rad = np.atleast_1d(np.asarray(yaw_rad, dtype=np.float64))
        n = len(xy)
        lane_index = np.full(n, -1, dtype=np.int64)
        station = np.zeros(n)
        distance = np.full(n, np.inf)
        if self.n_lanes == 0 or n == 0:
            return lane_index, station, distance
        geometry = self._lane_geometry
        k = min(16, len(self.lane_points))
        dist, idx = self._point_tree.query(xy, k=k, distance_upper_bound=max_distance_m)
        dist = dist.reshape(n, k)
        idx = idx.reshape(n, k)
        found = idx < len(self.lane_points)
        safe_idx = np.where(found, idx, 0)
        heading_ok = np.abs(wrap_angle(geometry["yaw"][safe_idx] - yaw_rad[:, None])) < MAX_PROJECTION_HEADING_ERROR_RAD
        ok = found & heading_ok
        first = np.argmax(ok, axis=1)
        has = ok[np.arange(n), first]
        best_point = safe_idx[np.arange(n), first]
        lane_index[has] = geometry["point_lane"][best_point[has]]
        distance[has] = dist[np.arange(n), first][has]
        # refine the station by projecting onto the segment after (or before) the matched point
        station[has] = self._refine_station(xy[has], best_point[has])
        return lane_index, station, distance

    def _refine_station(self, xy: NDArray[np.float64], point: NDArray[np.int64]) -> NDArray[np.float64]:
        geometry = self._lane_geometry
        lane = geometry["point_lane"][point]
        last = self.lane_offsets[lane + 1] - 1
        a = np.where(point < last, point, point - 1)
        b = a + 1
        pa, pb = self.lane_points[a], self.lane_points[b]
        seg = pb - pa
        seg_len2 = np.maximum((seg**2).sum(axis=1), 1e-12)
        t = np.clip(((xy - pa) * seg).sum(axis=1) / seg_len2, 0.0, 1.0)
        return geometry["station"][a] + t * np.sqrt(seg_len2)

    def walk(
        self,
        xy: NDArray[np.floating],
        yaw_rad: NDArray[np.floating],
        distance_m: NDArray[np.floating],
        max_hops: int = 64,
    ) -> WalkResult:
        """Drive ``distance_m`` along the lane graph from each pose (forward if > 0, backward if < 0).

        ``xy`` is ``[N, 2]``, ``yaw_rad`` ``[N]``, ``distance_m`` ``[N]`` or ``[N, S]`` (several
        stations per pose, e.g. a whole trajectory). At a junction the straightest continuation is
        taken. The result has the shape of ``distance_m``.
        """
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        distance = np.asarray(distance_m, dtype=np.float64)
        squeeze = distance.ndim == 1
        if squeeze:
            distance = distance[:, None]
        n_stations = distance.shape[1]
        start_lane, start_station, _ = self.project(xy, yaw_rad)
        geometry = self._lane_geometry
        lane = np.repeat(start_lane, n_stations)
        matched = lane >= 0
        station = np.repeat(start_station, n_stations) + distance.reshape(-1)
        reached = matched.copy()
        lane = np.where(matched, lane, 0)
        length = geometry["length"]
        for _ in range(max_hops):
            ahead = reached & (station > length[lane])
            behind = reached & (station < 0)
            if not (ahead.any() or behind.any()):
                break
            next_lane = geometry["straight_successor"][lane]
            can = ahead & (next_lane >= 0)
            station = np.where(can, station - length[lane], station)
            lane = np.where(can, next_lane, lane)
            reached &= ~(ahead & ~can)
            prev_lane = geometry["straight_predecessor"][lane]
            can = behind & (prev_lane >= 0)
            lane = np.where(can, prev_lane, lane)
            station = np.where(can, station + length[np.where(can, prev_lane, 0)], station)
            reached &= ~(behind & ~can)
        reached &= (station >= 0) & (station <= length[lane])
        if self.n_lanes == 0:
            out_xy = np.full((len(lane), 2), np.nan)
            out_yaw = np.full(len(lane), np.nan)
        else:
            clipped = np.clip(station, 0.0, length[lane])
            g = geometry["lane_base"][lane] + clipped
            gs = geometry["global_station"]
            out_xy = np.stack(
                [np.interp(g, gs, self.lane_points[:, 0]), np.interp(g, gs, self.lane_points[:, 1])], axis=-1
            )
            point = np.clip(np.searchsorted(gs, g, side="right") - 1, 0, len(gs) - 1)
            point = np.minimum(point, self.lane_offsets[lane + 1] - 1)
            out_yaw = geometry["yaw"][point]
        out_lane = np.where(matched, lane, -1)
        shape = distance.shape[:1] if squeeze else distance.shape
        return WalkResult(
            xy=out_xy.reshape(*shape, 2),
            yaw_rad=out_yaw.reshape(shape),
            lane_index=out_lane.reshape(shape),
            reached=reached.reshape(shape),
        )

    def segments(self, points_per_segment: int, spacing_m: float) -> LaneSegments:
        """Every lane resampled at ``spacing_m`` and cut into pieces of ``points_per_segment`` points.

        Consecutive pieces share their boundary point, so a lane stays continuous. Cached.
        """
        key = f"segments-{points_per_segment}-{spacing_m}"
        if key not in self._cache:
            pieces, valids, lanes = [], [], []
            step = points_per_segment - 1
            for lane in range(self.n_lanes):
                points = resample_polyline(self.lane(lane), spacing_m)
                for start in range(0, max(len(points) - 1, 1), step):
                    chunk = points[start : start + points_per_segment]
                    if len(chunk) < 2:
                        continue
                    piece = np.zeros((points_per_segment, 2))
                    piece[: len(chunk)] = chunk
                    valid = np.zeros(points_per_segment, dtype=bool)
                    valid[: len(chunk)] = True
                    pieces.append(piece)
                    valids.append(valid)
                    lanes.append(lane)
            self._cache[key] = LaneSegments(
                xy=np.asarray(pieces, dtype=np.float64).reshape(-1, points_per_segment, 2),
                valid=np.asarray(valids, dtype=bool).reshape(-1, points_per_segment),
                lane_index=np.asarray(lanes, dtype=np.int64),
            )
        return self._cache[key]  # type: ignore[return-value]

    def nearest_segments(
        self,
        origin_xy: NDArray[np.floating],
        count: int,
        points_per_segment: int,
        spacing_m: float,
        chunk_size: int = 2048,
    ) -> NDArray[np.int64]:
        """Indices ``[N, count]`` of the segments nearest each origin ``[N, 2]``, nearest first; -1 pads.

        The distance of a segment is the distance to its nearest point; ties go to the lower
        segment index. Candidates come from a tree over segment centres; a row whose candidates
        cannot be proven to hold the ``count`` nearest (by the bounding-circle bound) is widened
        to every segment, so the answer is exact.
        """
        origins_all: NDArray[np.float64] = np.atleast_2d(np.asarray(origin_xy, dtype=np.float64))
        segs = self.segments(points_per_segment, spacing_m)
        n = len(origins_all)
        out = np.full((n, count), -1, dtype=np.int64)
        if len(segs) == 0 or n == 0:
            return out
        tree_key = f"centretree-{points_per_segment}-{spacing_m}"
        if tree_key not in self._cache:
            n_valid = segs.valid.sum(axis=1, keepdims=True)
            centre = (segs.xy * segs.valid[..., None]).sum(axis=1) / n_valid
            spread = np.where(segs.valid, np.linalg.norm(segs.xy - centre[:, None], axis=-1), 0.0)
            self._cache[tree_key] = (cKDTree(centre), float(spread.max()))
        centre_tree: cKDTree
        max_radius_m: float
        centre_tree, max_radius_m = self._cache[tree_key]  # type: ignore[misc]
        n_segments = len(segs)
        n_candidates = min(n_segments, 2 * count + 16)
        for start in range(0, n, chunk_size):
            origins = origins_all[start : start + chunk_size]
            centre_dist, candidates = centre_tree.query(origins, k=n_candidates)
            centre_dist = centre_dist.reshape(len(origins), n_candidates)
            candidates = candidates.reshape(len(origins), n_candidates)
            chosen, kth_dist = _nearest_among(segs, origins, candidates, count)
            proven = (n_candidates == n_segments) | (centre_dist[:, -1] - max_radius_m >= kth_dist)
            if not proven.all():
                widen = np.flatnonzero(~proven)
                every = np.broadcast_to(np.arange(n_segments), (len(widen), n_segments))
                chosen[widen], _ = _nearest_among(segs, origins[widen], every, count)
            out[start : start + len(origins), : chosen.shape[1]] = chosen
        return out


def _nearest_among(
    segs: LaneSegments, origins: NDArray[np.float64], candidates: NDArray[np.int64], count: int
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The ``count`` nearest of each row's candidate segments (-1 pads) and the count-th distance."""
    # squared distances to every candidate point, invalid points at +inf: [n, c, P]
    dx = segs.x_padded[candidates] - origins[:, 0, None, None]
    dy = segs.y_padded[candidates] - origins[:, 1, None, None]
    distance = np.sqrt((dx * dx + dy * dy).min(axis=-1))  # [n, c]
    # ties by segment index: sort candidates by index first, then stably by distance
    by_index = np.argsort(candidates, axis=1, kind="stable")
    candidates = np.take_along_axis(candidates, by_index, axis=1)
    distance = np.take_along_axis(distance, by_index, axis=1)
    order = np.argsort(distance, axis=1, kind="stable")[:, :count]
    chosen = np.take_along_axis(candidates, order, axis=1)
    chosen_dist = np.take_along_axis(distance, order, axis=1)
    chosen = np.where(np.isfinite(chosen_dist), chosen, -1)
    kth = chosen_dist[:, -1] if chosen_dist.shape[1] == count else np.full(len(origins), np.inf)
    return chosen, kth


def _to_csr(lists: Sequence[Sequence[int]]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    offsets = np.zeros(len(lists) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(x) for x in lists])
    flat = np.asarray([v for x in lists for v in x], dtype=np.int64)
    return offsets, flat


def _polygons_to_arrays(
    drivable_area: shapely.Geometry | Sequence[shapely.Geometry],
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    geoms = [drivable_area] if isinstance(drivable_area, shapely.Geometry) else list(drivable_area)
    polygons: list[shapely.Polygon] = []
    for geom in geoms:
        if geom is None or geom.is_empty:
            continue
        if isinstance(geom, shapely.Polygon):
            polygons.append(geom)
        elif isinstance(geom, shapely.MultiPolygon | shapely.GeometryCollection):
            polygons.extend(g for g in geom.geoms if isinstance(g, shapely.Polygon) and not g.is_empty)
        else:
            raise DataError(f"drivable area must be polygons, got {geom.geom_type}")
    rings: list[NDArray[np.float64]] = []
    poly_ring_offsets = [0]
    for polygon in polygons:
        rings.append(np.asarray(polygon.exterior.coords, dtype=np.float64)[:, :2])
        rings.extend(np.asarray(r.coords, dtype=np.float64)[:, :2] for r in polygon.interiors)
        poly_ring_offsets.append(len(rings))
    ring_offsets = np.zeros(len(rings) + 1, dtype=np.int64)
    ring_offsets[1:] = np.cumsum([len(r) for r in rings])
    points = np.concatenate(rings) if rings else np.zeros((0, 2))
    return points, ring_offsets, np.asarray(poly_ring_offsets, dtype=np.int64)
