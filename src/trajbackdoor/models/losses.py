"""The AutoBot-Ego training loss, as the reference code computes it, fully vectorised.

Four parts (docs/method.md, "Model and metrics": the loss):

1. ``nll``: per mode the negative log-likelihood of the true future (Laplace by default, as the
   reference code does; a bivariate Gaussian with correlation as the paper's text says; ``mse``, half
   the squared error, a Gaussian of unit scale: a mean estimator, for diagnostics), summed
   over x, y and the valid future steps, weighted by the mode posterior (computed without gradient).
2. ``entropy``: entropy_weight x batch mean of the largest, over modes, time-summed entropy of the
   bivariate Gaussians with the predicted scales and correlation (the reference uses this Gaussian
   entropy whatever the NLL family).
3. ``kl``: kl_weight x KL(posterior || prior), batch mean; only the prior gets gradient.
4. ``ade_fde``: wta_weight x batch mean of the smallest, over modes, ADE + FDE of the means.

Only valid future steps of the target (``fut_valid[:, 0]``) count; FDE is taken at the last valid
step; a sample without any valid future step contributes nothing. The returned parts are the
weighted terms, so they sum to the total.
"""

from __future__ import annotations

import math

import torch

from trajbackdoor.core.errors import ConfigError, ModelError
from trajbackdoor.models.base import Batch, Prediction

NLL_FAMILIES = ("laplace", "gaussian", "mse")
_LOG_2PI = math.log(2.0 * math.pi)


def nll_per_mode(
    prediction: Prediction, future_xy: torch.Tensor, future_valid: torch.Tensor, family: str = "laplace"
) -> torch.Tensor:
    """Negative log-likelihood [B, K] of the future [B, T, 2] under each mode, summed over valid steps."""
    diff = future_xy[:, None].float() - prediction.xy.float()  # [B, K, T, 2]
    scale = prediction.scale.float()
    if family == "laplace":
        step = (torch.log(2.0 * scale) + diff.abs() / scale).sum(-1)
    elif family == "gaussian":
        rho = _rho(prediction)
        one_minus = 1.0 - rho.square()
        z = diff / scale
        mahal = (z[..., 0].square() + z[..., 1].square() - 2.0 * rho * z[..., 0] * z[..., 1]) / one_minus
        step = _LOG_2PI + torch.log(scale).sum(-1) + 0.5 * torch.log(one_minus) + 0.5 * mahal
    elif family == "mse":
        step = 0.5 * diff.square().sum(-1)  # the predicted scales get no gradient from this term
    else:
        raise ConfigError(f"nll family {family!r} unknown; choose one of {NLL_FAMILIES}")
    return (step * future_valid[:, None].to(step.dtype)).sum(-1)


def gaussian_entropy(prediction: Prediction) -> torch.Tensor:
    """Entropy [B, K, T] of the bivariate Gaussians N(mean, sigma, rho) of every step."""
    rho = _rho(prediction)
    log_scale = torch.log(prediction.scale.float()).sum(-1)
    return 1.0 + _LOG_2PI + log_scale + 0.5 * torch.log(1.0 - rho.square())


def displacement(
    prediction: Prediction, future_xy: torch.Tensor, future_valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """ADE and FDE [B, K] of every mode's mean over the valid steps (FDE at the last valid step)."""
    dist = torch.linalg.vector_norm(prediction.xy.float() - future_xy[:, None].float(), dim=-1)  # [B, K, T]
    mask = future_valid[:, None].to(dist.dtype)
    count = mask.sum(-1).clamp_min(1.0)
    ade = (dist * mask).sum(-1) / count
    steps = future_valid.shape[-1]
    last = (steps - 1) - torch.argmax(future_valid.flip(-1).to(torch.int8), dim=-1)  # [B]
    any_valid = future_valid.any(-1).to(dist.dtype)[:, None]
    index = last[:, None, None].expand(dist.shape[0], dist.shape[1], 1)
    fde = dist.gather(-1, index).squeeze(-1) * any_valid
    return ade, fde


def checked_target_future(prediction: Prediction, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """The target's future ``[B, T, 2]`` (zeros at invalid steps) and its validity, checked against the prediction.

    Raises :class:`ModelError` on mismatched shapes, and on a non-finite value at a valid step (it
    would silently poison every gradient).
    """
    future_xy = batch.fut_xy[:, 0]
    future_valid = batch.fut_valid[:, 0].bool()
    if future_xy.shape[0] != prediction.xy.shape[0] or future_xy.shape[1] != prediction.xy.shape[2]:
        raise ModelError(
            f"batch fut_xy has shape {tuple(batch.fut_xy.shape)} but the prediction has "
            f"{prediction.xy.shape[2]} future steps for {prediction.xy.shape[0]} samples"
        )
    if not bool(torch.isfinite(torch.where(future_valid[..., None], future_xy, 0.0)).all()):
        raise ModelError("batch fut_xy: non-finite value at a valid future step of the target")
    return torch.where(future_valid[..., None], future_xy, 0.0), future_valid


def autobot_loss(
    prediction: Prediction,
    batch: Batch,
    *,
    nll: str = "laplace",
    entropy_weight: float = 40.0,
    kl_weight: float = 20.0,
    wta_weight: float = 100.0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Total loss and its weighted parts ``nll``, ``entropy``, ``kl``, ``ade_fde`` (they sum to the total)."""
    future_xy, future_valid = checked_target_future(prediction, batch)
    nll_bk = nll_per_mode(prediction, future_xy, future_valid, nll)  # [B, K]
    log_prior = torch.log(prediction.probs.float().clamp_min(1e-12))
    with torch.no_grad():
        posterior = torch.softmax(log_prior - nll_bk, dim=-1)
    nll_term = (posterior * nll_bk).sum(-1).mean()

    entropy = (gaussian_entropy(prediction) * future_valid[:, None].float()).sum(-1)  # [B, K]
    entropy_term = entropy_weight * entropy.max(-1).values.mean()

    kl = (torch.special.xlogy(posterior, posterior) - posterior * log_prior).sum(-1)
    kl_term = kl_weight * kl.mean()

    ade, fde = displacement(prediction, future_xy, future_valid)
    wta_term = wta_weight * (ade + fde).min(-1).values.mean()

    parts = {"nll": nll_term, "entropy": entropy_term, "kl": kl_term, "ade_fde": wta_term}
    return nll_term + entropy_term + kl_term + wta_term, parts


def _rho(prediction: Prediction) -> torch.Tensor:
    if prediction.rho is None:
        return torch.zeros(prediction.xy.shape[:-1], dtype=torch.float32, device=prediction.xy.device)
    return prediction.rho.float()
