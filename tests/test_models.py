"""AutoBot-Ego and constant velocity behind the uniform interface: shapes, equivalence of the fast
and plain paths, masking, the loss, bad input."""

from __future__ import annotations

import dataclasses
import itertools

import pytest
import torch

from trajbackdoor.core.errors import ModelError
from trajbackdoor.models.autobot import AutoBotEgo, build_autobot, with_path
from trajbackdoor.models.base import MODELS, Batch, Prediction, Predictor, Prunable, SocialAttention, Trainable
from trajbackdoor.models.baselines import ConstantVelocity
from trajbackdoor.models.layers import dropout_mask, fast_dropout, keep_mask, lane_channels, lane_features
from trajbackdoor.models.losses import autobot_loss, nll_per_mode
from trajbackdoor.models.synthetic import plausible_batch
from trajbackdoor.training.config import import_models

SHAPES = {"max_lanes": 12, "lane_points": 10}


def tiny(modes: int = 5, fast: bool = True, **overrides: object) -> AutoBotEgo:
    torch.manual_seed(0)
    return build_autobot("small", modes=modes, fast=fast, **SHAPES, **overrides).eval()


def batch_for(size: int = 6, seed: int = 0, **shapes: int) -> Batch:
    return plausible_batch(size, seed=seed, **{**SHAPES, **shapes})


@pytest.mark.parametrize("modes", [1, 5])
def test_prediction_shapes_probs_and_scales(modes: int) -> None:
    model, batch = tiny(modes), batch_for()
    with torch.no_grad():
        prediction = model(batch)
    assert prediction.xy.shape == (6, modes, 12, 2)
    assert prediction.scale.shape == (6, modes, 12, 2)
    assert prediction.probs.shape == (6, modes)
    assert torch.allclose(prediction.probs.sum(-1), torch.ones(6), atol=1e-6)
    assert bool((prediction.scale > 0).all())
    assert prediction.rho is not None and bool((prediction.rho.abs() < 0.9 + 1e-6).all())
    assert model.embed(batch).shape == (6, 64)


def test_paper_preset_has_the_reference_parameter_count() -> None:
    model = build_autobot("paper", modes=5)
    n = sum(p.numel() for p in model.parameters())
    assert abs(n - 1.47e6) / 1.47e6 < 0.03, n
    assert (model.config.d_model, model.config.heads, model.config.ff) == (128, 16, 384)
    assert (model.config.max_lanes, model.config.lane_points) == (100, 40)


def test_registry_builds_both_models() -> None:
    assert isinstance(MODELS["autobot-ego"](preset="small", modes=1), AutoBotEgo)
    baseline = MODELS["constant-velocity"](history_frames=5, future_frames=12, max_lanes=64)
    assert isinstance(baseline, ConstantVelocity) and baseline.trainable is False


@pytest.mark.parametrize("modes", [1, 5])
def test_fast_path_matches_plain_path_on_the_same_weights(modes: int) -> None:
    plain = tiny(modes, fast=False)
    fast32 = with_path(plain, True, bf16=False).eval()
    fast16 = with_path(plain, True, bf16=True).eval()
    batch = batch_for(8, seed=3)
    with torch.no_grad():
        ref, p32, p16 = plain(batch), fast32(batch), fast16(batch)
        emb_ref, emb32 = plain.embed(batch), fast32.embed(batch)
    for name in ("xy", "scale", "probs", "rho"):
        assert torch.allclose(getattr(p32, name), getattr(ref, name), atol=1e-4, rtol=1e-4), name
    assert torch.allclose(emb32, emb_ref, atol=1e-4)
    # bf16 autocast over the transformer layers: centimetres at tens of metres.
    assert (p16.xy - ref.xy).abs().max() < 0.05
    assert (p16.probs - ref.probs).abs().max() < 0.02


@pytest.mark.parametrize("modes", [1, 5])
def test_fast_path_gradients_match_plain_path(modes: int) -> None:
    plain = tiny(modes, fast=False, dropout=0.0)
    fast = with_path(plain, True, bf16=False)
    batch = batch_for(6, seed=4)
    grads = []
    for model in (plain, fast):
        model.train()
        loss, _ = model.loss(model(batch), batch)
        model.zero_grad()
        loss.backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    mode_branch = [name for name in grads[0] if name.startswith(("mode_", "mode_seeds"))]
    assert mode_branch
    if modes == 1:
        # One mode: its probability is 1 whatever the logit, so the plain path's mode-branch gradients
        # are exactly 0 and the fast path, which skips the branch, leaves them unset.
        assert all(not bool(grads[0][name].any()) for name in mode_branch)
        assert not any(name in grads[1] for name in mode_branch)
        assert set(grads[1]) == set(grads[0]) - set(mode_branch)
    for name, g in grads[0].items():
        assert torch.allclose(grads[1].get(name, torch.zeros_like(g)), g, atol=1e-3, rtol=1e-3), name


def test_fast_path_training_mode_has_the_same_output_distribution() -> None:
    plain = tiny(5, fast=False, dropout=0.3)
    fast = with_path(plain, True, bf16=False)
    batch = batch_for(16, seed=11)
    draws = {}
    for name, model in (("plain", plain), ("fast", fast)):
        model.train()
        torch.manual_seed(12)
        with torch.no_grad():
            draws[name] = torch.stack([model(batch).xy for _ in range(16)])  # dropout draws
    spread = {name: float(d.std(0).mean()) for name, d in draws.items()}
    assert spread["plain"] > 0.0 and abs(spread["fast"] / spread["plain"] - 1.0) < 0.15, spread
    mean_gap = float((draws["fast"].mean(0) - draws["plain"].mean(0)).abs().mean())
    assert mean_gap < 0.5 * spread["plain"], (mean_gap, spread)


def test_fast_dropout_has_the_dropout_distribution() -> None:
    torch.manual_seed(2)
    x = torch.ones(400_000)
    for p in (0.1, 0.3):
        drop = dropout_mask(x, p)
        assert abs(float(drop.float().mean()) - p) < 0.005
        y = fast_dropout(x, p, training=True)
        values = torch.unique(y)
        assert values.numel() == 2 and float(values[0]) == 0.0
        assert float(values[1]) == pytest.approx(1.0 / (1.0 - p))
        assert abs(float(y.mean()) - 1.0) < 0.01
    assert fast_dropout(x, 0.1, training=False) is x
    # successive masks are independent
    a, b = dropout_mask(x, 0.5), dropout_mask(x, 0.5)
    assert abs(float((a & b).float().mean()) - 0.25) < 0.005


def test_padding_slots_do_not_change_the_output() -> None:
    batch = batch_for(6, seed=5)
    # Sample 0: make sure it has a padding agent slot and padding lane points to perturb.
    batch.hist_valid[0, -1] = False
    batch.lane_valid[0, -1] = False
    batch.lane_valid[0, 0, -3:] = False
    perturbed = dataclasses.replace(batch, hist_xy=batch.hist_xy.clone(), lane_xy=batch.lane_xy.clone())
    perturbed.hist_xy[~batch.hist_valid] = 37.0
    perturbed.lane_xy[~batch.lane_valid] = -55.0
    perturbed.lane_xy[0, -1] = float("nan")  # NaN in a padded slot is padding, not an error
    for fast in (False, True):
        model = tiny(5, fast=fast, bf16=False)
        with torch.no_grad():
            a, b = model(batch), model(perturbed)
        assert torch.equal(a.xy, b.xy) and torch.equal(a.probs, b.probs)
    # ...while a valid point does matter.
    moved = dataclasses.replace(batch, lane_xy=batch.lane_xy.clone())
    moved.lane_xy[0, 0, 0] += 5.0
    with torch.no_grad():
        assert not torch.equal(model(batch).xy, model(moved).xy)


def test_lane_yaw_follows_the_points() -> None:
    xy = torch.tensor([[[[0.0, 0.0], [1.0, 1.0], [1.0, 2.0], [9.0, 9.0]]]])
    valid = torch.tensor([[[True, True, True, False]]])
    yaw = lane_features(xy, valid)[0, 0, :, 2]
    expected = torch.tensor([torch.pi / 4, torch.pi / 2, torch.pi / 2, 0.0])
    assert torch.allclose(yaw, expected, atol=1e-6)


def test_loss_parts_finite_and_loss_decreases() -> None:
    torch.manual_seed(1)
    model = build_autobot("small", modes=5, **SHAPES, dropout=0.0, d_model=32, heads=4, map_heads=4, ff=64)
    batch = batch_for(16, seed=6)
    optimiser = torch.optim.Adam(model.parameters(), lr=5e-3)
    losses = []
    for _ in range(8):
        loss, parts = model.loss(model(batch), batch)
        assert set(parts) == {"nll", "entropy", "kl", "ade_fde"}
        assert all(bool(torch.isfinite(v)) for v in parts.values())
        assert torch.allclose(sum(parts.values()), loss)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    assert all(b < a for a, b in itertools.pairwise(losses)), losses
    assert losses[-1] < 0.97 * losses[0], losses


def test_loss_counts_only_valid_future_steps() -> None:
    model, batch = tiny(5), batch_for(4, seed=7)
    with torch.no_grad():
        prediction = model(batch)
    batch.fut_valid[:, 0, 8:] = False
    changed = dataclasses.replace(batch, fut_xy=batch.fut_xy.clone())
    changed.fut_xy[:, 0, 8:] += 100.0
    for family in ("laplace", "gaussian", "mse"):
        a, _ = autobot_loss(prediction, batch, nll=family)
        b, _ = autobot_loss(prediction, changed, nll=family)
        assert torch.equal(a, b)


def test_mse_family_is_half_the_squared_error_of_each_mode() -> None:
    model, batch = tiny(3), batch_for(4, seed=11)
    with torch.no_grad():
        prediction = model(batch)
    valid = batch.fut_valid[:, 0].bool()
    future = torch.where(valid[..., None], batch.fut_xy[:, 0], 0.0)
    expected = 0.5 * ((prediction.xy - future[:, None]) ** 2).sum(-1)  # [B, K, T]
    expected = (expected * valid[:, None]).sum(-1)
    assert torch.allclose(nll_per_mode(prediction, future, valid, "mse"), expected, rtol=1e-5)


def test_winner_takes_all_term_is_exact_on_a_perfect_mode() -> None:
    model, batch = tiny(5), batch_for(4, seed=8)
    with torch.no_grad():
        prediction = model(batch)
    prediction.xy[:, 2] = batch.fut_xy[:, 0]
    _, parts = autobot_loss(prediction, batch)
    assert float(parts["ade_fde"]) == pytest.approx(0.0, abs=1e-5)


def test_constant_velocity_continues_a_straight_line() -> None:
    batch = batch_for(2, seed=9, max_lanes=4, lane_points=5)
    t = torch.arange(5, dtype=torch.float32) - 4.0
    batch.hist_xy[:, 0] = torch.stack([3.0 * t, 0.5 * t], dim=-1)
    batch.hist_valid[:, 0] = True
    batch.hist_valid[1, 0, 3] = False  # a gap: velocity from frames 2 and 4
    batch.hist_xy[1, 0, 3] = 99.0
    model = ConstantVelocity(history_frames=5, future_frames=12, modes=3)
    prediction = model(batch)
    steps = torch.arange(1, 13, dtype=torch.float32)
    expected = torch.stack([3.0 * steps, 0.5 * steps], dim=-1)
    assert prediction.xy.shape == (2, 3, 12, 2)
    assert torch.allclose(prediction.xy, expected.expand(2, 3, 12, 2), atol=1e-5)
    assert torch.allclose(prediction.probs.sum(-1), torch.ones(2))


def test_bad_input_raises_model_error() -> None:
    model = tiny(5)
    good = batch_for(3, seed=10)
    wrong_agents = batch_for(3, seed=10, max_agents=6)
    wrong_lanes = batch_for(3, seed=10, max_lanes=7)
    wrong_history = batch_for(3, seed=10, history_frames=4)
    for bad, text in ((wrong_agents, "hist_xy"), (wrong_lanes, "lane_xy"), (wrong_history, "history_frames")):
        with pytest.raises(ModelError, match=text):
            model(bad)
    nan = dataclasses.replace(good, hist_xy=good.hist_xy.clone())
    nan.hist_xy[1, 0, -1, 0] = float("nan")
    with pytest.raises(ModelError, match="non-finite"):
        model(nan)
    no_present = dataclasses.replace(good, hist_valid=good.hist_valid.clone())
    no_present.hist_valid[2, 0, -1] = False
    with pytest.raises(ModelError, match="present"):
        model(no_present)
    with torch.no_grad():
        prediction = model(good)
    wrong_future = batch_for(3, seed=10, future_frames=10)
    with pytest.raises(ModelError, match="future"):
        model.loss(prediction, wrong_future)
    with pytest.raises(ModelError):
        ConstantVelocity(history_frames=5)(wrong_history)


def test_fast_lane_channels_and_keep_mask_match_their_plain_forms() -> None:
    batch = batch_for(8, seed=12)
    valid = batch.lane_valid.clone()
    valid[:, :, 4] = False  # interior gaps: isolated points and segment ends
    valid[0, 0, 6:] = False
    valid[0, 0, 8] = True
    xy = torch.where(valid[..., None], batch.lane_xy, 0.0)
    plain = lane_features(xy, valid).permute(0, 3, 1, 2)
    assert torch.allclose(lane_channels(xy, valid.float()), plain, atol=1e-6, rtol=0.0)
    torch.manual_seed(3)
    x = torch.ones(200_000)
    drop = dropout_mask(x, 0.1)
    torch.manual_seed(3)
    keep = keep_mask(x, 0.1, scale=1.0 / 0.9)
    assert torch.equal(keep == 0.0, drop)  # the same bits: the complement of the bool mask
    assert torch.unique(keep).tolist() == [0.0, pytest.approx(1.0 / 0.9)]


def test_keep_mask_in_bf16_and_at_the_ends_of_the_probability_range() -> None:
    x = torch.ones(100_000)
    torch.manual_seed(4)
    keep32 = keep_mask(x, 0.3)
    torch.manual_seed(4)
    keep16 = keep_mask(x, 0.3, dtype=torch.bfloat16)
    assert keep16.dtype == torch.bfloat16 and torch.equal(keep16.float(), keep32)
    assert abs(float(keep32.mean()) - 0.7) < 0.01 and torch.unique(keep32).tolist() == [0.0, 1.0]
    assert torch.equal(keep_mask(x, 1e-7, scale=2.0), torch.full_like(x, 2.0))  # rounds to p = 0: all kept
    assert not bool(keep_mask(x, 1.0 - 1e-7).any())  # rounds to p = 1: all dropped


#: What each built-in model offers beyond the Predictor contract (a model registered later is checked
#: against Predictor only).
CAPABILITIES = {
    "autobot-ego": {Trainable, SocialAttention, Prunable},
    "constant-velocity": set(),
    "wayformer": {Trainable, Prunable},
}


def _registered_models() -> dict[str, torch.nn.Module]:
    import_models()
    torch.manual_seed(0)
    return {name: factory(preset="small", modes=2, **SHAPES).eval() for name, factory in sorted(MODELS.items())}


def test_every_registered_model_is_a_predictor_and_has_the_capabilities_it_claims() -> None:
    models = _registered_models()
    assert set(CAPABILITIES) <= set(models)
    batch = batch_for(4, seed=1)
    for name, model in models.items():
        assert isinstance(model, Predictor), name
        with torch.no_grad():
            prediction, embedding = model(batch), model.embed(batch)
        assert isinstance(prediction, Prediction) and prediction.xy.shape[0] == 4, name
        assert embedding.ndim == 2 and embedding.shape[0] == 4, name
        assert isinstance(model.trainable, bool) and model.trainable == isinstance(model, Trainable), name
        has = {capability for capability in (Trainable, SocialAttention, Prunable) if isinstance(model, capability)}
        if name in CAPABILITIES:
            assert has == CAPABILITIES[name], name
        if isinstance(model, SocialAttention):
            with torch.no_grad():
                weights = model.social_attention(batch)
            assert weights.shape == (4, batch.hist_xy.shape[1]), name
            assert torch.allclose(weights.sum(-1), torch.ones(4), atol=1e-5), name
        if isinstance(model, Prunable):
            linear1, linear2 = model.prunable_layer()
            owned = {id(module) for module in model.modules()}
            assert id(linear1) in owned and id(linear2) in owned, name
            assert linear1.out_features == linear2.in_features, name  # the ReLU units between them


def test_a_module_without_the_interface_is_not_a_predictor() -> None:
    layer = torch.nn.Linear(2, 2)
    assert not isinstance(layer, Predictor)
    assert not isinstance(layer, (Trainable, SocialAttention, Prunable))


def test_the_registry_carries_each_model_s_presets_and_description() -> None:
    from trajbackdoor.models import presets
    from trajbackdoor.models.base import MODEL_INFO

    import_models()
    assert set(MODEL_INFO) == set(MODELS)
    assert MODEL_INFO["autobot-ego"].presets is presets.PRESETS
    assert MODEL_INFO["wayformer"].presets is presets.WAYFORMER_PRESETS
    assert MODEL_INFO["constant-velocity"].presets == {}  # takes no preset
    assert all(info.description for info in MODEL_INFO.values())
