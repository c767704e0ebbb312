"""Named AutoBot-Ego sizes: the paper's configuration and a small one for demos on 2 CPU cores.

A preset holds hyperparameters and the data shapes it was meant for; the data shapes given to
:func:`trajbackdoor.models.autobot.build_autobot` (the dataset's) take precedence.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from trajbackdoor.core.errors import ConfigError

#: name -> keyword arguments of :class:`trajbackdoor.models.autobot.AutoBotConfig`.
PRESETS: dict[str, dict[str, Any]] = {
    # Girgis et al. (ICLR 2022) nuScenes configuration, ~1.47 M parameters: d 128, 16 heads,
    # 2 encoder blocks (temporal + social) + 2 decoder layers, ff 384, dropout 0.1,
    # target + 7 neighbours, 100 lane segments x 40 points.
    "paper": {
        "d_model": 128,
        "heads": 16,
        "map_heads": 8,
        "encoder_blocks": 2,
        "decoder_layers": 2,
        "ff": 384,
        "dropout": 0.1,
        "max_agents": 8,
        "max_lanes": 100,
        "lane_points": 40,
    },
    # Demo size (0.29 M parameters with 5 modes): d 64, 8 heads (4 for the map), 1 encoder block +
    # 2 decoder layers (the map attention sits before the second decoder layer), ff 192, on the
    # default dataset shapes (64 lanes x 20 points): sized so that the demo's two trainings fit in
    # minutes on 2 CPU cores (its throughput: bench/README.md, bench/model.py --preset small).
    "small": {
        "d_model": 64,
        "heads": 8,
        "map_heads": 4,
        "encoder_blocks": 1,
        "decoder_layers": 2,
        "ff": 192,
        "dropout": 0.1,
        "max_agents": 8,
        "max_lanes": 64,
        "lane_points": 20,
    },
}


def preset(name: str) -> dict[str, Any]:
    """A copy of the preset's keyword arguments; a clear error for an unknown name."""
    if name not in PRESETS:
        raise ConfigError(f"unknown AutoBot preset {name!r}; choose one of {sorted(PRESETS)}")
    return dict(PRESETS[name])


#: name -> keyword arguments of :class:`trajbackdoor.models.wayformer.WayformerConfig`.
WAYFORMER_PRESETS: dict[str, dict[str, Any]] = {
    # UniTraj's Wayformer configuration: d 256, 4 heads, 192 latent queries, 2 encoder layers (after the
    # latent cross-attention), 8 decoder layers, ff 1024, dropout 0.1; one token per lane point (the
    # paper's roadgraph segments), on AutoBot's paper shapes (100 lane segments x 40 points). UniTraj
    # predicts 6 modes; the mode count is the run's (--modes).
    "paper": {
        "d_model": 256,
        "heads": 4,
        "latents": 192,
        "encoder_layers": 2,
        "decoder_layers": 8,
        "ff": 1024,
        "dropout": 0.1,
        "lane_tokens": "points",
        "max_agents": 8,
        "max_lanes": 100,
        "lane_points": 40,
    },
    # Demo size for 2 CPU cores: d 64, 4 heads, 32 latents, 1 encoder + 2 decoder layers, ff 256, one token
    # per lane segment (max-pooled points), on the default dataset shapes (64 lanes x 20 points).
    "small": {
        "d_model": 64,
        "heads": 4,
        "latents": 32,
        "encoder_layers": 1,
        "decoder_layers": 2,
        "ff": 256,
        "dropout": 0.1,
        "lane_tokens": "polylines",
        "max_agents": 8,
        "max_lanes": 64,
        "lane_points": 20,
    },
}


def wayformer_preset(name: str) -> dict[str, Any]:
    """A copy of the Wayformer preset's keyword arguments; a clear error for an unknown name."""
    if name not in WAYFORMER_PRESETS:
        raise ConfigError(f"unknown Wayformer preset {name!r}; choose one of {sorted(WAYFORMER_PRESETS)}")
    return dict(WAYFORMER_PRESETS[name])


#: The data shapes a model is built for; given ones (the dataset's) take precedence over a preset's.
SHAPE_NAMES = ("history_frames", "future_frames", "max_agents", "max_lanes", "lane_points")


def config_values(
    model: str,
    defaults: Mapping[str, Any],
    preset_values: Mapping[str, Any],
    shapes: Mapping[str, int | None],
    overrides: Mapping[str, Any],
) -> dict[str, Any]:
    """A model config's fields: its defaults, then the preset, the given data shapes, and ``overrides``.

    Raises :class:`ConfigError` naming the unknown ``overrides`` of ``model`` (a config field name each).
    """
    values: dict[str, Any] = {**defaults, **preset_values}
    values.update({key: value for key, value in shapes.items() if value is not None})
    unknown = sorted(set(overrides) - set(defaults))
    if unknown:
        raise ConfigError(f"unknown {model} option(s) {unknown}; known: {sorted(defaults)}")
    values.update(overrides)
    return values
