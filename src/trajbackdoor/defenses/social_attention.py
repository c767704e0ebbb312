"""Social-attention filter (test-time; the extended paper's defense): drop agents the target listens to too much.

The model's social attention says how much the target's encoding draws on each agent
(``model.social_attention(batch)``: AutoBot-Ego's last social layer, averaged over heads and
history frames). A trigger works through that attention, so a triggering agent tends to get more
weight than an agent at its place normally gets. Per agent the figure is the log of its weight
relative to an even share (``log(w * n_agents)``), compared as a one-sided robust z-score with clean
agents of the same relevance bin (behind / beside / ahead x distance band, see
:mod:`~trajbackdoor.defenses.testtime`); an input is flagged when its top agent passes the clean
threshold, and its prediction is redone without that agent (one forward of the flagged inputs).

Cost: one attention pass per input (the encoder only) and one forward per flagged input, against
the counterfactual removal's one forward per neighbour.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray

from trajbackdoor.defenses.base import register_defense
from trajbackdoor.defenses.model_access import predictions, social_attention
from trajbackdoor.defenses.testtime import (
    AgentScores,
    RelevanceBins,
    TestTimeDefense,
    TestTimeOptions,
    neighbour_candidates,
)

#: Weights below this count as this (log of 0 is not a figure).
WEIGHT_FLOOR = 1e-6


def relative_log_weight(weights: NDArray[np.floating], present: NDArray[np.bool_]) -> NDArray[np.float64]:
    """``log(w * n)`` per agent ``[N, A]``: 0 = an even share among the ``n`` agents present."""
    count = np.maximum(np.asarray(present, bool).sum(axis=1, keepdims=True), 1)
    return np.log(np.maximum(np.asarray(weights, np.float64), WEIGHT_FLOOR) * count)


@register_defense("social-attention")
class SocialAttentionFilter(TestTimeDefense[TestTimeOptions]):
    """Test-time: flags inputs where one agent gets anomalously much of the target's social attention for its place."""

    def __init__(self, options: TestTimeOptions | None = None, **values: object):
        super().__init__(options, **values)
        self.bins: RelevanceBins | None = None

    def agent_scores(self, model: torch.nn.Module, arrays: dict[str, NDArray], fit: bool) -> AgentScores:
        options = self.options
        base = predictions(model, arrays, options.batch_size)
        weights = social_attention(model, arrays, None, options.batch_size)
        candidates, bins = neighbour_candidates(arrays)
        present = candidates.copy()
        present[:, 0] = True
        figure = relative_log_weight(weights, present)
        if fit:
            self.bins = RelevanceBins.fit(bins[candidates], figure[candidates])
        assert self.bins is not None, "fit on clean inputs first"
        scores = np.full(candidates.shape, np.nan)
        scores[candidates] = self.bins.z(bins[candidates], figure[candidates])[:, 0]
        return AgentScores(agent_scores=scores, xy=base["xy"], probs=base["probs"], model_calls=2 * len(scores))
