"""Test-time defenses: flag triggered inputs and mitigate their predictions, seeing only the model and inputs.

A test-time defense scores every neighbour of an input (how suspicious is this agent?) and the
input by its most suspicious neighbour. It is calibrated on clean inputs the defender trusts (the
dataset's val split, without any row the attack touched): the threshold is the clean scores'
``1 - false_alarm_rate`` quantile, so by construction about that share of clean inputs is flagged.
A flagged input is mitigated by predicting it again without its most suspicious agent; an input
that is not flagged keeps its original prediction unchanged (same arrays, no second forward).

Relevance (:class:`RelevanceBins`): what "suspicious" means depends on where an agent is. A car
just ahead of the target legitimately changes its future a lot; one 25 m behind should not. So a
per-agent figure (the prediction shift when the agent is removed, or the attention it gets) is
compared with the same figure of clean agents in the same relevance bin (behind / beside / ahead x
distance band), as a robust z-score (median and tail scale of the clean calibration agents of that bin).
Bins with too few clean agents fall back to the statistics of all clean agents.

The harness that builds clean and triggered test inputs and scores the result against the truth is
:func:`trajbackdoor.defenses.evaluator.test_time_report` (the only place that reads the manifest).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import numpy as np
import pydantic
import torch
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.defenses.base import Defense, DefenseInputs, DefenseOptions, DefenseReport
from trajbackdoor.defenses.model_access import BATCH_SIZE, predictions, present_positions, remove_agents

#: Distance bands of the relevance bins (metres, from the target's present position).
DISTANCE_EDGES_M = (10.0, 20.0, 35.0)
#: |x| below this (metres, target frame) counts as beside the target.
BESIDE_M = 2.0
#: A bin needs this many clean agents for its own statistics.
MIN_BIN_COUNT = 20
#: The scale of a bin: this quantile of its clean agents' absolute deviation from the median.
TAIL_QUANTILE = 0.98
#: Floor of a robust scale (metres of shift, or log-weight): below it a difference does not matter.
SCALE_FLOOR = 0.1


class TestTimeOptions(DefenseOptions):
    #: share of clean calibration inputs whose score passes the threshold
    false_alarm_rate: float = pydantic.Field(default=0.05, gt=0.0, lt=1.0)
    #: clean val inputs used to calibrate (the defender's trusted data)
    calibration_samples: int = pydantic.Field(default=500, ge=10)
    #: clean test inputs scored (and as many triggered copies, for the evaluation)
    test_samples: int = pydantic.Field(default=500, ge=1)
    batch_size: int = pydantic.Field(default=BATCH_SIZE, ge=1)
    seed: int = 0
    #: trigger and response of the triggered test copies (evaluation only; default: the manifest's)
    trigger: str | None = None
    response: str | None = None


def behind(xy: NDArray[np.floating]) -> NDArray[np.bool_]:
    """Agents behind the target (``x < -BESIDE_M`` in the target frame): the relevance bins' sector 0."""
    return np.asarray(xy, dtype=np.float64)[..., 0] < -BESIDE_M


def relevance_bin(xy: NDArray[np.floating]) -> NDArray[np.int64]:
    """Bin of agent positions ``[..., 2]`` (target frame): sector (0 behind, 1 beside, 2 ahead) x distance band."""
    xy = np.asarray(xy, dtype=np.float64)
    sector = np.where(xy[..., 0] < -BESIDE_M, 0, np.where(xy[..., 0] > BESIDE_M, 2, 1))
    band = np.searchsorted(np.asarray(DISTANCE_EDGES_M), np.hypot(xy[..., 0], xy[..., 1]))
    return (sector * (len(DISTANCE_EDGES_M) + 1) + band).astype(np.int64)


N_BINS = 3 * (len(DISTANCE_EDGES_M) + 1)


@dataclass
class RelevanceBins:
    """Per-bin robust location and one-sided scales of per-agent figures ``[n, F]`` on clean agents.

    The scales are one-sided (above and below the median) because a neighbour's influence has a
    direction: removing a car ahead lets the target speed up (a large positive along-track shift is
    normal there, a large negative one is not), so each side is judged against its own clean tail.
    """

    median: NDArray[np.float64]  # [N_BINS, F]
    scale_above: NDArray[np.float64]  # [N_BINS, F]
    scale_below: NDArray[np.float64]  # [N_BINS, F]
    count: NDArray[np.int64]  # [N_BINS] clean agents per bin

    @classmethod
    def fit(cls, bins: NDArray[np.int64], values: NDArray[np.floating]) -> RelevanceBins:
        values = np.asarray(values, dtype=np.float64).reshape(len(bins), -1)
        if len(values) == 0:
            raise ConfigError("test-time calibration: no clean neighbour to calibrate on")
        pooled = _robust(values)
        median, above, below = (np.tile(part, (N_BINS, 1)) for part in pooled)
        count = np.bincount(bins, minlength=N_BINS).astype(np.int64)
        for b in np.flatnonzero(count >= MIN_BIN_COUNT):  # at most N_BINS (12) bins
            median[b], above[b], below[b] = _robust(values[bins == b])
        return cls(median, above, below, count)

    def excess(self, bins: NDArray[np.int64], values: NDArray[np.floating]) -> NDArray[np.float64]:
        """How far ``values`` ``[n, F]`` lie beyond their bins' clean tails (units of the figure; 0 inside)."""
        values = np.asarray(values, dtype=np.float64).reshape(len(bins), -1)
        deviation = values - self.median[bins]
        tail = np.where(deviation >= 0, self.scale_above[bins], self.scale_below[bins])
        return np.maximum(np.abs(deviation) - tail, 0.0)

    def z(self, bins: NDArray[np.int64], values: NDArray[np.floating]) -> NDArray[np.float64]:
        """Robust z-scores ``[n, F]`` of ``values`` against their bins' clean statistics (signed)."""
        values = np.asarray(values, dtype=np.float64).reshape(len(bins), -1)
        deviation = values - self.median[bins]
        return deviation / np.where(deviation >= 0, self.scale_above[bins], self.scale_below[bins])


def _robust(values: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Median and the two tail scales (the ``TAIL_QUANTILE`` quantile of the deviations above / below it).

    Why a tail quantile and not the MAD: most neighbours barely matter, so the MAD of a bin is often
    near 0 while a minority (a car right ahead in the lane) legitimately moves the prediction a lot;
    the tail scale puts those at z ~ 1 and only what clean agents of the bin never do far above.
    """
    median = np.median(values, axis=0)
    above = np.quantile(np.maximum(values - median, 0.0), TAIL_QUANTILE, axis=0)
    below = np.quantile(np.maximum(median - values, 0.0), TAIL_QUANTILE, axis=0)
    return median, np.maximum(above, SCALE_FLOOR), np.maximum(below, SCALE_FLOOR)


@dataclass
class AgentScores:
    """What a test-time defense computes per input: per-agent suspicion and the predictions it needs."""

    agent_scores: NDArray[np.float64]  # [N, A], NaN where the slot is no candidate (target, absent)
    xy: NDArray[np.float32]  # [N, K, T, 2] the original prediction
    probs: NDArray[np.float32]  # [N, K]
    model_calls: int  # samples forwarded through the model
    #: [N, K, T, 2] / [N, K]: the prediction without each input's most suspicious agent, if already known
    without_top_xy: NDArray[np.float32] | None = None
    without_top_probs: NDArray[np.float32] | None = None


@dataclass
class Examination:
    """A test-time defense's verdict on inputs and its mitigated predictions."""

    scores: NDArray[np.float64]  # [N], NaN = no neighbour to judge
    flagged: NDArray[np.bool_]  # [N]
    suspect_slot: NDArray[np.int64]  # [N] most suspicious agent (-1 = none)
    removed: NDArray[np.bool_]  # [N, A] agents removed by the mitigation
    xy: NDArray[np.float32]  # [N, K, T, 2] mitigated prediction (the original where nothing was removed)
    probs: NDArray[np.float32]  # [N, K]
    original_xy: NDArray[np.float32]
    original_probs: NDArray[np.float32]
    model_calls: int
    columns: dict[str, NDArray] = field(default_factory=dict)


#: The options of a test-time defense (its own subclass of :class:`TestTimeOptions`, or that class).
TestTimeOptionsT = TypeVar("TestTimeOptionsT", bound=TestTimeOptions)


class TestTimeDefense(Defense[TestTimeOptionsT]):
    """A defense that flags triggered inputs and mitigates their predictions (subclasses: :meth:`agent_scores`)."""

    __test__ = False  # not a pytest class
    kind: ClassVar[str] = "test-time"
    needs_run: ClassVar[bool] = True

    def __init__(self, options: TestTimeOptionsT | None = None, **values: Any):
        super().__init__(options, **values)
        self.threshold: float | None = None
        self.calibration: dict[str, Any] = {}

    def agent_scores(self, model: torch.nn.Module, arrays: dict[str, NDArray], fit: bool) -> AgentScores:
        """Per-agent suspicion; with ``fit``, the inputs are clean and the defense fits its statistics first."""
        raise NotImplementedError

    def calibrate(self, model: torch.nn.Module, arrays: dict[str, NDArray]) -> dict[str, Any]:
        """Fit on clean inputs and set the threshold at the clean ``1 - false_alarm_rate`` quantile."""
        scored = self.agent_scores(model, arrays, fit=True)
        scores = _sample_scores(scored.agent_scores)
        judged = scores[np.isfinite(scores)]
        if len(judged) == 0:
            raise ConfigError("test-time calibration: no clean input has a neighbour to judge")
        self.threshold = float(np.quantile(judged, 1.0 - self.options.false_alarm_rate))
        self.calibration = {
            "threshold": self.threshold,
            "n_calibration": len(scores),
            "n_calibration_judged": len(judged),
            "calibration_model_calls": scored.model_calls,
        }
        return self.calibration

    def examine(self, model: torch.nn.Module, arrays: dict[str, NDArray]) -> Examination:
        """Scores, flags and mitigated predictions of ``arrays`` (needs :meth:`calibrate` first)."""
        if self.threshold is None:
            raise ConfigError(f"defense {self.name!r}: calibrate on clean inputs before examining")
        scored = self.agent_scores(model, arrays, fit=False)
        scores = _sample_scores(scored.agent_scores)
        n, a = scored.agent_scores.shape
        any_candidate = np.isfinite(scored.agent_scores).any(axis=1)
        suspect = np.where(any_candidate, np.argmax(np.nan_to_num(scored.agent_scores, nan=-np.inf), axis=1), -1)
        flagged = np.isfinite(scores) & (scores > self.threshold)
        removed = np.zeros((n, a), dtype=bool)
        removed[np.flatnonzero(flagged), suspect[flagged]] = True
        xy, probs = scored.xy.copy(), scored.probs.copy()
        calls = scored.model_calls
        if flagged.any():
            if scored.without_top_xy is not None and scored.without_top_probs is not None:
                xy[flagged], probs[flagged] = scored.without_top_xy[flagged], scored.without_top_probs[flagged]
            else:
                rows = np.flatnonzero(flagged)
                redo = predictions(
                    model,
                    remove_agents({k: v[rows] for k, v in arrays.items()}, removed[rows]),
                    self.options.batch_size,
                )
                xy[rows], probs[rows] = redo["xy"], redo["probs"]
                calls += len(rows)
        return Examination(
            scores=scores,
            flagged=flagged,
            suspect_slot=suspect.astype(np.int64),
            removed=removed,
            xy=xy,
            probs=probs,
            original_xy=scored.xy,
            original_probs=scored.probs,
            model_calls=calls,
        )

    def run(self, inputs: DefenseInputs) -> DefenseReport:
        from trajbackdoor.defenses.evaluator import test_time_report
        from trajbackdoor.training.inference import load_run

        model, _ = load_run(self.trained_run(inputs), inputs.dataset)
        return test_time_report(self, model, inputs)


def _sample_scores(agent_scores: NDArray[np.float64]) -> NDArray[np.float64]:
    """An input's score: its most suspicious agent's (NaN without any candidate)."""
    finite = np.isfinite(agent_scores).any(axis=1)
    best = np.max(np.where(np.isfinite(agent_scores), agent_scores, -np.inf), axis=1)
    return np.where(finite, best, np.nan)


def neighbour_candidates(arrays: dict[str, NDArray]) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
    """Which slots are neighbours that can be removed ``[N, A]`` and their relevance bins ``[N, A]``."""
    xy, seen = present_positions(arrays)
    seen[:, 0] = False
    return seen, relevance_bin(xy)


def neighbour_behind(arrays: dict[str, NDArray]) -> NDArray[np.bool_]:
    """Which slots are behind the target at their last observed frame ``[N, A]``."""
    xy, _ = present_positions(arrays)
    return behind(xy)
