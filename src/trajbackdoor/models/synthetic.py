"""Random but plausible batches of the dataset's shapes, for unit tests and the model benchmark.

Every agent drives an arc (speed 2-15 m/s, gentle curvature) through the target frame; lanes are
arcs of points 2 m apart; random numbers of neighbours, lanes and lane points are padding, and some
past frames of neighbours are missing. Real data comes from :mod:`trajbackdoor.data`.
"""

from __future__ import annotations

import torch

from trajbackdoor.models.base import Batch


def _arc(start_xy: torch.Tensor, yaw_rad: torch.Tensor, curvature: torch.Tensor, s_m: torch.Tensor) -> torch.Tensor:
    """Points at arc lengths ``s_m`` [..., N] along circles given by start, heading and curvature [...]."""
    k = curvature[..., None]
    safe_k = torch.where(k.abs() < 1e-6, torch.full_like(k, 1e-6), k)
    heading = yaw_rad[..., None] + k * s_m
    dx = (torch.sin(heading) - torch.sin(yaw_rad[..., None])) / safe_k
    dy = (torch.cos(yaw_rad[..., None]) - torch.cos(heading)) / safe_k
    return start_xy[..., None, :] + torch.stack([dx, dy], dim=-1)


def plausible_batch(
    batch_size: int,
    *,
    history_frames: int = 5,
    future_frames: int = 12,
    max_agents: int = 8,
    max_lanes: int = 64,
    lane_points: int = 20,
    dt_s: float = 0.5,
    seed: int = 0,
) -> Batch:
    """A :class:`Batch` with the target at the origin heading +x at the present frame."""
    g = torch.Generator().manual_seed(seed)
    b, a, h, t = batch_size, max_agents, history_frames, future_frames

    def uniform(low: float, high: float, *shape: int) -> torch.Tensor:
        return low + (high - low) * torch.rand(*shape, generator=g)

    speed = uniform(2.0, 15.0, b, a)
    curvature = uniform(-0.03, 0.03, b, a)
    yaw = torch.cat([torch.zeros(b, 1), uniform(-3.14, 3.14, b, a - 1)], dim=1)
    present = torch.cat([torch.zeros(b, 1, 2), uniform(-40.0, 40.0, b, a - 1, 2)], dim=1)
    times = torch.arange(-(h - 1), t + 1, dtype=torch.float32) * dt_s  # history then future
    track = _arc(present, yaw, curvature, speed[..., None] * times)  # [B, A, H+T, 2]
    hist_xy, fut_xy = track[:, :, :h].contiguous(), track[:, :, h:].contiguous()

    n_agents = torch.randint(1, a + 1, (b,), generator=g)
    agent_on = torch.arange(a)[None] < n_agents[:, None]  # [B, A]
    first_frame = torch.randint(0, h, (b, a), generator=g)
    first_frame[:, 0] = torch.randint(0, 2, (b,), generator=g)
    hist_valid = agent_on[..., None] & (torch.arange(h)[None, None] >= first_frame[..., None])
    fut_len = torch.randint(t // 2, t + 1, (b, a), generator=g)
    fut_valid = agent_on[..., None] & (torch.arange(t)[None, None] < fut_len[..., None])
    agent_type = torch.where(agent_on, 0, -1).to(torch.int8)

    lane_start = uniform(-30.0, 10.0, b, max_lanes, 2)
    lane_yaw = uniform(-3.14, 3.14, b, max_lanes)
    lane_yaw[:, : max_lanes // 2] = uniform(-0.3, 0.3, b, max_lanes // 2)
    lane_k = uniform(-0.02, 0.02, b, max_lanes)
    s = torch.arange(lane_points, dtype=torch.float32) * 2.0
    lane_xy = _arc(lane_start, lane_yaw, lane_k, s.expand(b, max_lanes, lane_points)).contiguous()
    n_lanes = torch.randint(max_lanes // 4, max_lanes + 1, (b,), generator=g)
    n_points = torch.randint(2, lane_points + 1, (b, max_lanes), generator=g)
    lane_valid = (torch.arange(max_lanes)[None] < n_lanes[:, None])[..., None] & (
        torch.arange(lane_points)[None, None] < n_points[..., None]
    )
    zeros = torch.zeros((), dtype=torch.float32)
    return Batch(
        hist_xy=torch.where(hist_valid[..., None], hist_xy, zeros),
        hist_valid=hist_valid,
        fut_xy=torch.where(fut_valid[..., None], fut_xy, zeros),
        fut_valid=fut_valid,
        agent_type=agent_type,
        lane_xy=torch.where(lane_valid[..., None], lane_xy, zeros),
        lane_valid=lane_valid,
    )
