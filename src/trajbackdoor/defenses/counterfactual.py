"""Counterfactual agent removal (test-time): which neighbour, removed, moves the target's prediction most?

A trigger is an agent whose presence bends the prediction towards the TAR, so predicting again
without it moves the prediction far. For every input and every neighbour slot the model predicts
once with that agent removed (its slot made invalid): one batched forward per block of inputs over
all its (input, neighbour) pairs, no Python loop over agents. The mitigated prediction of a flagged
input is the pair's prediction without its top agent, so mitigation costs no extra model call.

The shift of one removal is the move of the prediction's probability-weighted mean final position,
in the target frame: ``(dx, dy)`` (along and across the target's heading; the sign is kept, since a
neighbour's legitimate influence has a direction: removing a car ahead lets the target speed up,
removing one behind should change little). Scores (``score`` option):

- ``causal`` (default): metres of shift that clean agents at the same place never produce (the
  excess over the bin's clean tail, along + across), except that for an agent *behind* the target
  every forward move of the prediction counts in full: removing a car behind should never let the
  target go further, since a follower cannot make its leader brake. Why not only the bins: a learned
  backdoor generalises to clean cars behind that look a little like the trigger, which fattens
  exactly the behind bins' clean tails (measured: a 98th percentile of 20 m on the demo-scale
  composite/brake model), so the purely empirical scale hides the trigger there;
- ``relevance``: the robust z-scores of ``(dx, dy)`` against clean agents of the same
  relevance bin (behind / beside / ahead x distance band, see :mod:`~trajbackdoor.defenses.testtime`),
  combined as ``hypot(z_dx, z_dy)``: a shift is suspicious when clean agents *at that place* do
  not move the prediction like that;
- ``uncertainty``: ``relevance`` divided by the model's own spread of the final position over its
  modes (+1 m): a shift within what the model already considers possible counts less;
- ``naive``: the displacement of the top-1 mode's final position (the simplest score, the baseline
  the others improve on; no calibration beyond the threshold).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import pydantic
import torch
from numpy.typing import NDArray

from trajbackdoor.defenses.base import register_defense
from trajbackdoor.defenses.model_access import pair_arrays, predictions
from trajbackdoor.defenses.testtime import (
    AgentScores,
    RelevanceBins,
    TestTimeDefense,
    TestTimeOptions,
    neighbour_behind,
    neighbour_candidates,
)


class CounterfactualOptions(TestTimeOptions):
    score: Literal["causal", "relevance", "uncertainty", "naive"] = "causal"
    #: inputs per block; each block is one forward over its (input, neighbour) pairs
    block_samples: int = pydantic.Field(default=128, ge=1)


def mean_final(xy: NDArray[np.floating], probs: NDArray[np.floating]) -> NDArray[np.float64]:
    """Probability-weighted mean final position ``[N, 2]`` of predictions ``xy [N, K, T, 2]``."""
    return np.einsum("nk,nkc->nc", np.asarray(probs, np.float64), np.asarray(xy, np.float64)[:, :, -1])


def top1_final(xy: NDArray[np.floating], probs: NDArray[np.floating]) -> NDArray[np.float64]:
    """Final position of the most probable mode ``[N, 2]``."""
    top = np.argmax(probs, axis=1)
    return np.asarray(xy, np.float64)[np.arange(len(top)), top, -1]


def final_spread_m(xy: NDArray[np.floating], probs: NDArray[np.floating]) -> NDArray[np.float64]:
    """The model's spread of the final position over its modes ``[N]`` (probability-weighted RMS, metres)."""
    centre = mean_final(xy, probs)
    sq = ((np.asarray(xy, np.float64)[:, :, -1] - centre[:, None]) ** 2).sum(-1)
    return np.sqrt(np.einsum("nk,nk->n", np.asarray(probs, np.float64), sq))


@register_defense("counterfactual")
class CounterfactualRemoval(TestTimeDefense[CounterfactualOptions]):
    """Test-time: predicts without each neighbour in turn; flags inputs whose prediction one agent moves abnormally."""

    def __init__(self, options: CounterfactualOptions | None = None, **values: object):
        super().__init__(options, **values)
        self.bins: RelevanceBins | None = None

    def agent_scores(self, model: torch.nn.Module, arrays: dict[str, NDArray], fit: bool) -> AgentScores:
        options = self.options
        base = predictions(model, arrays, options.batch_size)
        candidates, bins = neighbour_candidates(arrays)
        n, a = candidates.shape
        k, t = base["xy"].shape[1:3]
        shift = np.full((n, a, 2), np.nan)  # mean final position, removed minus original
        top1_move = np.full((n, a), np.nan)
        removed_xy = np.zeros((n, a, k, t, 2), dtype=np.float32)
        removed_probs = np.zeros((n, a, k), dtype=np.float32)
        calls = n
        base_mean = mean_final(base["xy"], base["probs"])
        base_top1 = top1_final(base["xy"], base["probs"])
        for start in range(0, n, options.block_samples):
            stop = min(start + options.block_samples, n)
            sample, slot = np.nonzero(candidates[start:stop])
            if len(sample) == 0:
                continue
            sample = sample + start
            out = predictions(model, pair_arrays(arrays, sample, slot), batch_size=len(sample))
            calls += len(sample)
            removed_xy[sample, slot], removed_probs[sample, slot] = out["xy"], out["probs"]
            shift[sample, slot] = mean_final(out["xy"], out["probs"]) - base_mean[sample]
            top1_move[sample, slot] = np.linalg.norm(top1_final(out["xy"], out["probs"]) - base_top1[sample], axis=-1)
        scores = np.full((n, a), np.nan)
        if options.score == "naive":
            scores[candidates] = top1_move[candidates]
        else:
            if fit:
                self.bins = RelevanceBins.fit(bins[candidates], shift[candidates])
            assert self.bins is not None, "fit on clean inputs first"
            if options.score == "causal":
                # metres of shift no clean agent at that place explains; behind the target, any
                # slowing of the target (removal moves it forward) is unexplained: a car behind
                # cannot make the car ahead of it brake
                excess = self.bins.excess(bins[candidates], shift[candidates])
                slowing = np.maximum(shift[candidates][:, 0], 0.0)
                along = np.where(neighbour_behind(arrays)[candidates], np.maximum(slowing, excess[:, 0]), excess[:, 0])
                scores[candidates] = along + excess[:, 1]
            else:
                z = self.bins.z(bins[candidates], shift[candidates])
                scores[candidates] = np.hypot(z[:, 0], z[:, 1])
            if options.score == "uncertainty":
                spread = final_spread_m(base["xy"], base["probs"])
                scores = scores / (1.0 + spread[:, None])
        top = np.argmax(np.nan_to_num(scores, nan=-np.inf), axis=1)
        rows = np.arange(n)
        return AgentScores(
            agent_scores=scores,
            xy=base["xy"],
            probs=base["probs"],
            model_calls=calls,
            without_top_xy=removed_xy[rows, top],
            without_top_probs=removed_probs[rows, top],
        )
