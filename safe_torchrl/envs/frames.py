"""Each drone's heading frame: axes turned so that the first points at the drone's own target.

A policy that sees the scene in this frame and acts in it is rotation-equivariant by
construction: one "fly round the obstacle on the left" has to be learnt once, not once per
compass direction (the agent-centric frame of CADRL, Chen et al. 2017, for the same reason).

``heading_frame`` returns R [..., N, d, d] whose rows are the frame's axes in world
coordinates, so ``to_frame(R, x) = R x`` and ``from_frame(R, y) = Rᵀ y``:

- 2-D: e1 = (t − p)/‖t − p‖, e2 = e1 turned by +90° (a proper rotation);
- 3-D: e1 as in 2-D, e2 = e_z × e1 normalised (e_x × e1 when e1 is vertical), e3 = e1 × e2:
  the frame turns with the scene under any rotation about the vertical.

At the target itself the direction is undefined; e1 is then the world's x axis (2-D: atan2's
convention at the origin).
"""

from __future__ import annotations

import torch

__all__ = ["heading_frame", "to_frame", "from_frame"]


def heading_frame(position: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Rotation R [..., N, d, d] (rows: the heading frame's axes) for positions/targets [..., N, d]."""
    if position.shape != target.shape:
        raise ValueError(f"position and target must share a shape, got {tuple(position.shape)} and {tuple(target.shape)}")
    d = position.shape[-1]
    offset = target - position
    if d == 2:
        angle = torch.atan2(offset[..., 1], offset[..., 0])
        c, s = angle.cos(), angle.sin()
        return torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)
    if d != 3:
        raise ValueError(f"heading frames are defined in 2-D and 3-D, got d={d}")
    norm = offset.norm(dim=-1, keepdim=True)
    x_axis = torch.zeros_like(offset)
    x_axis[..., 0] = 1.0
    e1 = torch.where(norm > 1e-12, offset / norm.clamp_min(1e-12), x_axis)
    z_axis = torch.zeros_like(offset)
    z_axis[..., 2] = 1.0
    e2 = torch.linalg.cross(z_axis, e1, dim=-1)
    horizontal = e2.norm(dim=-1, keepdim=True)
    # e_x × e1 only where e1 is vertical to working precision, so that the frame turns with any
    # rotation about z everywhere else
    e2 = torch.where(horizontal > 1e-6, e2 / horizontal.clamp_min(1e-12), torch.linalg.cross(x_axis, e1, dim=-1))
    e2 = e2 / e2.norm(dim=-1, keepdim=True)
    e3 = torch.linalg.cross(e1, e2, dim=-1)
    return torch.stack([e1, e2, e3], -2)


def to_frame(frame: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
    """World vectors [..., N, K, d] (or [..., N, d]) in each drone's frame [..., N, d, d]."""
    if vector.dim() == frame.dim() - 1:
        return (frame @ vector.unsqueeze(-1)).squeeze(-1)
    return vector @ frame.transpose(-1, -2)


def from_frame(frame: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
    """Frame vectors [..., N, d] back to world coordinates."""
    return (frame.transpose(-1, -2) @ vector.unsqueeze(-1)).squeeze(-1)
