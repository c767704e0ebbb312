"""The backdoor in the loop (issue 30): a SUMO episode in which an ego vehicle plans on predictions.

- :mod:`.scenario`: the brake-TAR gap-acceptance and curve-TAR cut-in scenarios (ego, target and
  attacker placed on a network);
- :mod:`.live`: :class:`~trajbackdoor.data.builder.SceneTracks` from the live SUMO histories, and the
  samples of the vehicles around the ego from the one sample builder;
- :mod:`.predictors`: oracle (the true future, from a copy of the simulation run ahead), constant
  velocity and trained runs;
- :mod:`.planner`: the prediction-aware planner (IDM toward the worst predicted gap, gap acceptance);
- :mod:`.attacker`: the composite trigger driven through SUMO, and where SUMO could not follow it;
- :mod:`.episode`: the loop; :mod:`.metrics`: per-episode figures and bootstrap intervals;
- :mod:`.runner`: a grid of cells x episodes on disk (resumable, one folder per episode);
- :mod:`.storyboard`: bird's-eye frames of one episode with the prediction, and the ego's speed.
"""
