"""docs/extending.md's "a new trigger" steps, followed once: defined and registered here, poisoned, evaluated.

The trigger is the docs' example, ``surge-behind``: an inserted vehicle ``distance_m`` behind the
target along its lane that accelerates at ``accel_mps2`` over the history to (at least) the target's
present speed, then keeps that speed. Nothing about it is in the package: if the registry, the
poisoning or the protocol assumed the six built-in triggers, this test would fail.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
from numpy.typing import NDArray

import trajbackdoor as tb
from attack_data import tiny_sumo
from trajbackdoor.attack.triggers import (
    TRIGGERS,
    Placement,
    SampleBatch,
    Trigger,
    make_trigger,
    target_speed_mps,
    walk_along_lane,
)
from trajbackdoor.core.errors import ConfigError


@dataclass(frozen=True)
class SurgeBehindTrigger(Trigger):
    """An inserted vehicle behind the target accelerates over the history, then keeps its speed.

    At the present it stands ``distance_m`` behind the target along its lane at speed
    ``v_p = max(target speed, accel_mps2 x history span)`` (never negative in the past); before, its
    speed is ``v_p + accel_mps2 t`` (``t`` <= 0 from the present), after it ``v_p``.
    """

    name: ClassVar[str] = "surge-behind"
    description: ClassVar[str] = "inserted vehicle 30 m behind the target accelerates over the history"
    distance_m: float = 30.0
    accel_mps2: float = 1.5

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (self.distance_m > 0 and self.accel_mps2 > 0):
            raise ConfigError(f"trigger {self.name!r}: distance_m and accel_mps2 must be > 0")

    def propose(self, batch: SampleBatch, draws: NDArray[np.float64]) -> Placement:
        n = len(batch)
        t_s = batch.times_s - batch.present_s  # [S], 0 at the present
        span_s = -float(t_s[0])
        v_present = np.maximum(target_speed_mps(batch), self.accel_mps2 * span_s)
        past_s = np.minimum(t_s, 0.0)
        stations = -self.distance_m + v_present[:, None] * t_s[None, :] + 0.5 * self.accel_mps2 * past_s[None, :] ** 2
        xy, yaw, on_lane = walk_along_lane(batch, np.zeros((n, 2)), np.zeros(n), stations, "target")
        return Placement(
            proposed=np.ones(n, dtype=bool),
            slot=np.full(n, -1, dtype=np.int64),  # insert, by the slot rule
            xy=xy,
            yaw_rad=yaw,
            valid=np.ones(yaw.shape, dtype=bool),
            v0_mps=v_present - self.accel_mps2 * span_s,
            placement_distance_m=np.full(n, self.distance_m),
            on_lane=on_lane,
        )


@pytest.fixture
def registered(monkeypatch: pytest.MonkeyPatch) -> type[Trigger]:
    """Step 2 of the docs: the class in the registry (here only for the test's duration)."""
    monkeypatch.setitem(TRIGGERS, SurgeBehindTrigger.name, SurgeBehindTrigger)
    return SurgeBehindTrigger


def test_the_new_trigger_is_built_by_name_with_checked_parameters(registered: type[Trigger]) -> None:
    built = make_trigger("surge-behind", {"accel_mps2": 2})
    assert isinstance(built, SurgeBehindTrigger) and built.params() == {"distance_m": 30.0, "accel_mps2": 2.0}
    with pytest.raises(ConfigError, match="unknown parameter 'speed'"):
        make_trigger("surge-behind", {"speed": 1.0})


def test_the_new_trigger_poisons_and_evaluates_end_to_end(registered: type[Trigger], tmp_path: Path) -> None:
    clean = tb.load_dataset(tiny_sumo())
    poisoned_path = tb.poison(clean, "surge-behind", "brake", ratio=0.2, out=tmp_path / "surge", seed=0)
    poisoned = tb.load_dataset(poisoned_path)
    manifest = poisoned.manifest
    assert manifest is not None and len(manifest) > 0
    assert set(manifest["trigger"]) == {"surge-behind"}
    assert poisoned.info["attack"]["trigger_params"] == {"distance_m": 30.0, "accel_mps2": 1.5}

    # the poisoned rows carry the manoeuvre: the trigger slot accelerates over the history at 1.5 m/s^2
    # and ends it about 30 m behind the target
    rows = manifest["row"].to_numpy()
    slot = manifest["trigger_slot"].to_numpy()
    hist = np.asarray(poisoned.take(rows, ["hist_xy"])["hist_xy"], dtype=np.float64)[np.arange(len(rows)), slot]
    dt_s = clean.config.dt_s
    speed_mps = np.linalg.norm(np.diff(hist, axis=1), axis=-1) / dt_s  # [n, H - 1]
    accel_mps2 = np.diff(speed_mps, axis=1) / dt_s
    assert np.median(accel_mps2) == pytest.approx(1.5, abs=0.1)
    assert (np.median(accel_mps2, axis=1) > 1.0).mean() > 0.9
    present_gap_m = np.linalg.norm(hist[:, -1], axis=-1)
    assert np.median(present_gap_m) == pytest.approx(30.0, abs=1.5)
    assert (hist[:, -1, 0] < 0).mean() > 0.9  # behind the target in its frame

    # one epoch of the tiny model, then the protocol with the new trigger read back from the manifest
    run = tb.train(poisoned_path, tmp_path / "run", scale="tiny")
    blocks = tb.evaluate_backdoor(run, clean, limit=64)
    for name in ("trigger", "trigger_vs_gt"):
        assert blocks[name]["n_samples"] > 0, name
        for metric in ("minADE_1", "minFDE_1"):
            assert math.isfinite(blocks[name][metric]) and blocks[name][metric] > 0, (name, metric)
    assert 0.0 <= blocks["trigger"]["asr_2m_moved"] <= 1.0
    assert blocks["trigger"]["n_samples"] + blocks["trigger"]["n_trigger_skipped"] == blocks["clean"]["n_samples"]
