"""Social-attention filter on the hand-built backdoor (its attention favours the trigger), and on AutoBot-Ego."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from defense_data import TRIGGER_SLOT, PlantedBackdoorModel, defense_setup, planted_arrays, single_thread
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.defenses.evaluator import auroc
from trajbackdoor.defenses.model_access import social_attention
from trajbackdoor.defenses.social_attention import SocialAttentionFilter
from trajbackdoor.models.autobot import build_autobot, with_path
from trajbackdoor.models.baselines import build_constant_velocity
from trajbackdoor.models.synthetic import plausible_batch

__all__ = ["defense_setup", "single_thread"]  # fixtures


def test_filter_flags_the_agent_with_planted_attention_and_mitigates() -> None:
    model = PlantedBackdoorModel()
    defense = SocialAttentionFilter(false_alarm_rate=0.05)
    defense.calibrate(model, planted_arrays(400, 0, triggered=False))
    clean = defense.examine(model, planted_arrays(200, 1, triggered=False))
    trig = defense.examine(model, planted_arrays(200, 1, triggered=True))
    truth = np.r_[np.zeros(200, bool), np.ones(200, bool)]
    assert auroc(np.nan_to_num(np.r_[clean.scores, trig.scores], nan=-np.inf), truth) >= 0.99
    assert trig.flagged.mean() >= 0.95 and (trig.suspect_slot[trig.flagged] == TRIGGER_SLOT).all()
    assert clean.flagged.mean() <= 0.12
    np.testing.assert_allclose(trig.xy[trig.flagged], clean.original_xy[trig.flagged], atol=1e-5)
    for exam in (clean, trig):  # nothing removed: the prediction is the original, bit for bit
        keep = ~exam.flagged
        np.testing.assert_array_equal(exam.xy[keep], exam.original_xy[keep])
    # calls: predictions and attention of every input, plus one redo per flagged input
    assert trig.model_calls == 2 * 200 + int(trig.flagged.sum())


def test_autobot_social_attention_is_its_plain_paths_attention() -> None:
    torch.manual_seed(0)
    model = with_path(build_autobot("small", max_lanes=64, lane_points=20), False).eval()
    batch = plausible_batch(6, seed=3)
    captured: dict[str, torch.Tensor] = {}

    def hook(_module: torch.nn.Module, _inputs: object, output: tuple[torch.Tensor, torch.Tensor]) -> None:
        captured["weights"] = output[1]

    model.social[-1].self_attn.register_forward_hook(hook)
    with torch.no_grad():
        model(batch)
        weights = model.social_attention(batch)
        fast = with_path(model, True, bf16=False).eval().social_attention(batch)
    reference = captured["weights"].view(6, 5, 8, 8)[:, :, 0].mean(1)  # target's row, mean over frames
    torch.testing.assert_close(weights, reference, atol=1e-6, rtol=0)
    torch.testing.assert_close(fast, reference, atol=1e-4, rtol=0)
    absent = ~batch.hist_valid.any(-1)
    assert (weights[absent] == 0).all()
    torch.testing.assert_close(weights.sum(-1), torch.ones(6))


def test_a_model_without_social_attention_is_refused() -> None:
    arrays = planted_arrays(4, 0, triggered=False)
    with pytest.raises(ConfigError, match="social_attention"):
        social_attention(build_constant_velocity(), arrays)


def test_cli_social_attention_on_a_trained_autobot(defense_setup: dict[str, Path], tmp_path: Path) -> None:
    from trajbackdoor.cli.app import main

    out = tmp_path / "sa"
    args = ["defend", "social-attention", "--data", str(defense_setup["poisoned"])]
    args += ["--run", str(defense_setup["autobot_run"]), "--out", str(out)]
    assert main([*args, "-o", "test_samples=40", "-o", "calibration_samples=40"]) in (0, None)
    report = json.loads((out / "report.json").read_text())
    assert report["kind"] == "test-time" and report["evaluation"]["n_poisoned"] == report["summary"]["n_triggered"]
    assert 0.0 <= report["summary"]["clean_flag_rate"] <= 0.25
