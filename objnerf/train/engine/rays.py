"""Rays: from pixels and poses, clipped to boxes, sorted into the paper's three regions, and
moved by learnable SE(3) pose corrections."""

from __future__ import annotations

import torch
from torch import nn

POSITIVE, NEGATIVE, MASKED, MISSES = 0, 1, 2, 3
"""Ray regions (paper Fig. 2). MISSES: the ray does not meet the object's box, so it cannot
affect the object and is never sampled."""


def camera_directions(u: torch.Tensor, v: torch.Tensor, fl_x: float, fl_y: float, cx: float, cy: float) -> torch.Tensor:
    """Camera-frame directions (OpenGL: -Z forward) through pixel centres, with z = -1."""
    return torch.stack([(u + 0.5 - cx) / fl_x, -(v + 0.5 - cy) / fl_y, -torch.ones_like(u)], dim=-1)


def world_rays(c2w: torch.Tensor, camera_dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Origins, unit directions and ``cos_theta`` (z-depth = distance * cos_theta) of rays with
    per-ray camera-to-world matrices ``c2w`` (N x 4 x 4 or 4 x 4) and camera dirs (N x 3)."""
    rotation = c2w[..., :3, :3]
    directions = (rotation @ camera_dirs[..., None])[..., 0] if rotation.dim() == 3 else camera_dirs @ rotation.T
    norm = directions.norm(dim=-1, keepdim=True)
    # contiguous: the samples gather their rays' origins row by row, 4x slower from the strided view
    origins = c2w[..., :3, 3].expand_as(directions).contiguous()
    return origins, directions / norm, 1.0 / norm[..., 0]


def intersect_aabb(origins: torch.Tensor, directions: torch.Tensor, aabb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Slab test: ``t_near``, ``t_far`` of each ray through the box ``aabb`` (2 x 3); rays that
    miss get ``t_near = t_far = +inf``. ``t_near`` is clamped at 0 (the box may hold the camera).

    The ray meets the box where all three slabs overlap: ``t_near = max_a min(t0_a, t1_a)``,
    ``t_far = min_a max(t0_a, t1_a)`` with ``t0_a = (lo_a - o_a) / d_a``.
    """
    with torch.no_grad():
        safe = torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
    inv = 1.0 / safe
    t0 = (aabb[0] - origins) * inv
    t1 = (aabb[1] - origins) * inv
    t_near = torch.minimum(t0, t1).amax(dim=-1).clamp(min=0.0)
    t_far = torch.maximum(t0, t1).amin(dim=-1)
    miss = t_far <= t_near
    inf = torch.full_like(t_near, float("inf"))
    return torch.where(miss, inf, t_near), torch.where(miss, inf, t_far)


def assign_regions(instance_ids: torch.Tensor, object_id: int, t_near_object: torch.Tensor,
                   t_near_by_id: dict[int, torch.Tensor]) -> torch.Tensor:
    """The region of each ray (paper, Method):

    - positive: its instance id is the object's;
    - masked: its id is another object's, and the ray meets that object's box before this
      object's box (the other object may hide this one: the pixel says nothing about it);
    - negative: every other ray that meets the object's box (background, or another object
      that cannot be in front);
    - misses: rays that do not meet the object's box.

    ``t_near_by_id[k]``: where each ray enters object k's box (+inf if it misses).
    """
    regions = torch.full_like(instance_ids, NEGATIVE, dtype=torch.uint8)
    hits = torch.isfinite(t_near_object)
    for other_id, t_near_other in t_near_by_id.items():
        if other_id == object_id:
            continue
        in_front = (instance_ids == other_id) & (t_near_other < t_near_object)
        regions[in_front] = MASKED
    regions[instance_ids == object_id] = POSITIVE
    regions[~hits] = MISSES
    return regions


# ----------------------------------------------------------------------------- SE(3)


def hat(omega: torch.Tensor) -> torch.Tensor:
    """N x 3 -> N x 3 x 3 skew-symmetric matrices, ``hat(w) v = w x v``."""
    zero = torch.zeros_like(omega[:, 0])
    wx, wy, wz = omega.unbind(-1)
    return torch.stack([zero, -wz, wy, wz, zero, -wx, -wy, wx, zero], dim=-1).reshape(-1, 3, 3)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """The exponential map of twists ``xi = (rho, omega)`` (N x 6) to N x 4 x 4 rigid motions.

    ``R = I + A W + B W^2`` and ``t = (I + B W + C W^2) rho`` with ``W = hat(omega)``,
    ``theta = |omega|``, ``A = sin(theta)/theta``, ``B = (1 - cos theta)/theta^2``,
    ``C = (theta - sin theta)/theta^3``; Taylor series near ``theta = 0``.
    """
    rho, omega = xi[:, :3], xi[:, 3:]
    theta_sq = (omega * omega).sum(-1)
    theta = torch.sqrt(theta_sq.clamp(min=1e-24))
    small = theta_sq < 1e-8
    a = torch.where(small, 1 - theta_sq / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24, (1 - torch.cos(theta)) / theta_sq.clamp(min=1e-24))
    c = torch.where(small, 1.0 / 6 - theta_sq / 120, (theta - torch.sin(theta)) / (theta_sq * theta).clamp(min=1e-36))
    w = hat(omega)
    w2 = w @ w
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand_as(w)
    rotation = eye + a[:, None, None] * w + b[:, None, None] * w2
    v = eye + b[:, None, None] * w + c[:, None, None] * w2
    out = torch.zeros(xi.shape[0], 4, 4, dtype=xi.dtype, device=xi.device)
    out[:, :3, :3] = rotation
    out[:, :3, 3] = (v @ rho[..., None])[..., 0]
    out[:, 3, 3] = 1.0
    return out


class PoseCorrection(nn.Module):
    """A learnable twist per training camera, applied in the camera frame:
    ``c2w = c2w_init @ exp(xi)``. Zero twists leave the poses as they are."""

    def __init__(self, initial_c2w: torch.Tensor, learnable: bool):
        super().__init__()
        self.register_buffer("initial", initial_c2w.float().clone())
        self.twist = nn.Parameter(torch.zeros(initial_c2w.shape[0], 6), requires_grad=learnable)

    def forward(self, camera_indices: torch.Tensor | None = None) -> torch.Tensor:
        if not self.twist.requires_grad and not bool(self.twist.any()):
            # fixed zero twists: exp(0) is the identity exactly, so the product would give the
            # initial poses (up to the sign of a zero); skip the exponentials and products
            return self.initial if camera_indices is None else self.initial.index_select(0, camera_indices)
        if camera_indices is None:
            return self.initial @ se3_exp(self.twist)
        return self.initial[camera_indices] @ se3_exp(self.twist[camera_indices])
