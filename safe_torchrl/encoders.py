"""SwarmEncoder: a size-agnostic observation encoder (deep sets over the nearest bodies).

Each drone i sees, in its heading frame (:mod:`safe_torchrl.envs.frames`: the first axis at its
own target),

* itself: the offset to its target, its velocity, the distance to its target;
* its ``k_teammates`` nearest teammates within ``sensing_radius``: relative position and velocity,
  centre distance;
* its ``k_obstacles`` nearest obstacles within ``sensing_radius``: relative position, surface
  distance, radius;

and aggregates each set permutation-invariantly: every member goes through a shared MLP φ, and the
members present (within the radius, and existing at all) are pooled by a masked mean and a masked
max. The drone's own features and the two pooled vectors go through a last MLP ρ into
``embedding_size`` values. No parameter depends on N or M, so one encoder reads a swarm of any
size; permuting the teammates or the obstacles does not change a drone's embedding, and
permuting the drones permutes the embeddings.

Examples:
    >>> import torch
    >>> from safe_torchrl.envs import DroneScenario, MultiDroneEnv
    >>> enc = SwarmEncoder(dim=2)
    >>> for n in (3, 12):
    ...     td = enc(MultiDroneEnv(DroneScenario(n_drones=n, n_obstacles=4, world_size=4.0), num_envs=2, seed=0).reset())
    ...     print(tuple(td["agents", "embedding"].shape))
    (2, 3, 64)
    (2, 12, 64)
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from safe_torchrl.envs.frames import heading_frame, to_frame

__all__ = ["SwarmEncoder"]


def _mlp(sizes: Sequence[int]) -> nn.Sequential:
    layers = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers)


def _pool(x: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """Masked mean and max over the members [..., K, F] present [..., K] → [..., 2F] (zeros if none)."""
    w = present.unsqueeze(-1).to(x.dtype)
    count = w.sum(-2)
    mean = (x * w).sum(-2) / count.clamp_min(1.0)
    top = x.masked_fill(~present.unsqueeze(-1), float("-inf")).amax(-2) if x.shape[-2] else x.new_zeros(
        *x.shape[:-2], x.shape[-1])
    top = torch.where(count > 0, top, torch.zeros_like(top))
    return torch.cat([mean, top], dim=-1)


class SwarmEncoder(TensorDictModuleBase):
    """Per-drone embedding of the drone and its nearest teammates and obstacles, for any N and M.

    Args:
        dim: 2 or 3.
        k_teammates, k_obstacles: how many nearest ones each drone reads (fewer are masked).
        sensing_radius: bodies whose centre is farther are masked (km); None: no limit.
        hidden: width of φ (per member) and of ρ.
        embedding_size: length of the output.
        position_key, velocity_key, target_key, obstacle_position_key, obstacle_radius_key, out_key:
            the keys read and written.

    Raises:
        ValueError: ``dim`` not 2 or 3, ``k_*`` < 1, ``sensing_radius`` not None or > 0, sizes < 1.
    """

    def __init__(self, dim: int = 2, k_teammates: int = 6, k_obstacles: int = 6, sensing_radius: float | None = 1.0,
                 hidden: int = 128, embedding_size: int = 64,
                 position_key: NestedKey = ("agents", "position"), velocity_key: NestedKey = ("agents", "velocity"),
                 target_key: NestedKey = ("agents", "target"),
                 obstacle_position_key: NestedKey = ("obstacles", "position"),
                 obstacle_radius_key: NestedKey = ("obstacles", "radius"),
                 out_key: NestedKey = ("agents", "embedding")) -> None:
        super().__init__()
        if dim not in (2, 3):
            raise ValueError(f"SwarmEncoder: dim must be 2 or 3, got {dim!r}")
        for name, value in dict(k_teammates=k_teammates, k_obstacles=k_obstacles, hidden=hidden,
                                embedding_size=embedding_size).items():
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"SwarmEncoder: {name} must be an int >= 1, got {value!r}")
        if sensing_radius is not None and not (isinstance(sensing_radius, (int, float)) and sensing_radius > 0):
            raise ValueError(f"SwarmEncoder: sensing_radius must be None or a number > 0, got {sensing_radius!r}")
        self.dim, self.k_teammates, self.k_obstacles = dim, k_teammates, k_obstacles
        self.sensing_radius = None if sensing_radius is None else float(sensing_radius)
        self.phi_team = _mlp([2 * dim + 1, hidden, hidden])
        self.phi_obstacle = _mlp([dim + 2, hidden, hidden])
        self.rho = nn.Sequential(_mlp([2 * dim + 1 + 4 * hidden, hidden]), nn.Linear(hidden, embedding_size))
        self.in_keys = [position_key, velocity_key, target_key, obstacle_position_key, obstacle_radius_key]
        self.out_keys = [out_key]

    def _nearest(self, offset: torch.Tensor, exists: torch.Tensor, k: int):
        """The k nearest of offsets [..., N, K, d] (world frame) among those that exist [..., N, K]:
        (offsets [..., N, k', d], distances, present [..., N, k'], indices)."""
        dist = offset.norm(dim=-1).masked_fill(~exists, float("inf"))
        k = min(k, dist.shape[-1])
        dist, idx = dist.topk(k, dim=-1, largest=False)
        present = torch.isfinite(dist)
        if self.sensing_radius is not None:
            present &= dist <= self.sensing_radius
        near = offset.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, offset.shape[-1]))
        return near, dist.masked_fill(~present, 0.0), present, idx

    def embed(self, position, velocity, target, obstacle_position, obstacle_radius) -> torch.Tensor:
        """The embeddings [*B, N, embedding_size] for plain tensors (shapes as the keys)."""
        *batch, n, d = position.shape
        if d != self.dim:
            raise ValueError(f"SwarmEncoder(dim={self.dim}) got positions of dimension {d}")
        frame = heading_frame(position, target)
        goal = target - position
        own = torch.cat([to_frame(frame, goal), to_frame(frame, velocity), goal.norm(dim=-1, keepdim=True)], -1)

        offset = position.unsqueeze(-3) - position.unsqueeze(-2)  # [*B, N, N, d]: p_j − p_i
        rel_v = velocity.unsqueeze(-3) - velocity.unsqueeze(-2)
        others = ~torch.eye(n, dtype=torch.bool, device=position.device).expand(*batch, n, n)
        near, dist, present, idx = self._nearest(offset, others, self.k_teammates)
        near_v = rel_v.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, d))
        team = torch.cat([to_frame(frame, near), to_frame(frame, near_v), dist.unsqueeze(-1)], -1)
        team = _pool(self.phi_team(team), present)

        m = obstacle_position.shape[-2]
        o_off = obstacle_position.unsqueeze(-3) - position.unsqueeze(-2)  # [*B, N, M, d]
        exists = torch.ones(*batch, n, m, dtype=torch.bool, device=position.device)
        near_o, dist_o, present_o, idx_o = self._nearest(o_off, exists, self.k_obstacles)
        radius = obstacle_radius.unsqueeze(-2).expand(*batch, n, m).gather(-1, idx_o)
        obst = torch.cat([to_frame(frame, near_o), (dist_o - radius).unsqueeze(-1) * present_o.unsqueeze(-1),
                          radius.unsqueeze(-1)], -1)
        obst = _pool(self.phi_obstacle(obst), present_o)
        return self.rho(torch.cat([own, team, obst], dim=-1))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.embed(*(tensordict.get(k) for k in self.in_keys)))
        return tensordict
