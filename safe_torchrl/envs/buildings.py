"""Buildings: axis-aligned boxes fixed in the world (2-D rectangles, 3-D boxes), the same in every scene.

A building k is the box {q : low_k ≤ q ≤ high_k} (per coordinate). Everything the scene needs of it
comes from the nearest point of the box to a point p, the clamp q_k(p) = min(max(p, low_k), high_k):

* contact: a drone of radius r touches building k when ‖q_k(p) − p‖ < r;
* sampling: starts and targets keep ``DroneScenario.building_safety_distance`` δ_b = r + margin from
  every building in every coordinate (outside the box grown by δ_b), disc obstacles keep their radius;
* observation: the offset q_k(p) − p and its length (:mod:`safe_torchrl.envs.observation`);
* route and reachability: :class:`BuildingGraph`, the shortest way round the grown boxes through their
  corners. The route (:mod:`safe_torchrl.envs.route`) flies at the way's next corner instead of the
  target, and goes round discs and teammates on the way there as before. A local rule alone fails
  here: beside a wall, a convex body covers half of the drone's view whatever its length, so the
  turn "nearest to the target's direction" flips sides as the drone passes the target's abscissa,
  and the drone dithers along the wall (measured on the city scene: the disc rule with buildings
  as chains of discs got 0.31 of its episodes home, docs/scenes.md). A sampled scene is kept only
  where every drone has a way to its target (the discs obstacles are not part of that check).

The shield keeps clear of buildings with their exact boxes
(:class:`~safe_torchrl.safety.bodies.Boxes`, added by ``HOCBFSafetyLayer.from_scenario``).
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import Dict, Sequence, Tuple

import torch

__all__ = ["building_bounds", "box_offset", "box_distance", "segment_clear", "BuildingGraph", "building_graph"]


def building_bounds(buildings: Sequence[Sequence[float]], dim: int, dtype=torch.float32,
                    device="cpu") -> Tuple[torch.Tensor, torch.Tensor]:
    """(low [K, d], high [K, d]) of buildings given as (low_1..low_d, high_1..high_d) each."""
    table = torch.as_tensor([list(b) for b in buildings], dtype=dtype, device=device).reshape(-1, 2 * dim)
    return table[:, :dim].contiguous(), table[:, dim:].contiguous()


def box_offset(point: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """q_k(p) − p [..., N, K, d]: from each point [..., N, d] to the nearest point of each box ([K, d] bounds)."""
    p = point.unsqueeze(-2)
    return torch.minimum(torch.maximum(p, low), high) - p


def box_distance(point: torch.Tensor, low: torch.Tensor, high: torch.Tensor, ord: float = 2) -> torch.Tensor:
    """Distance [..., N, K] from each point to each box (0 inside); ``ord=math.inf``: the largest coordinate gap."""
    return torch.linalg.vector_norm(box_offset(point, low, high), ord=ord, dim=-1)


def segment_clear(a: torch.Tensor, b: torch.Tensor, low: torch.Tensor, high: torch.Tensor, clearance: float) -> torch.Tensor:
    """[...] bool: whether the segment [a, b] ([..., d] each) stays out of the open boxes
    (low − clearance, high + clearance) ([K, d]): a slab test over each box's axes."""
    a, b = a.unsqueeze(-2), b.unsqueeze(-2)  # [..., 1, d]
    step = b - a
    lo, hi = low - clearance, high + clearance
    with torch.no_grad():
        safe = torch.where(step.abs() > 1e-12, step, torch.full_like(step, 1e-12))
        t0, t1 = (lo - a) / safe, (hi - a) / safe
        enter = torch.minimum(t0, t1).amax(-1).clamp(min=0.0)  # [..., K]
        leave = torch.maximum(t0, t1).amin(-1).clamp(max=1.0)
    return ~(enter < leave - 1e-6).any(-1)


class BuildingGraph:
    """Shortest ways round axis-aligned boxes: a visibility graph on their corners (Lozano-Pérez & Wesley 1979).

    The free space is the world minus each box grown by ``clearance`` to a larger box (the drone's
    safety distance δ_b in every coordinate: a little more than the rounded grown box at its corners).
    Its nodes are the grown boxes' corners pushed out by ``offset`` × clearance more (those inside
    another grown box dropped); two points see each other when the segment between them stays out of
    every grown box (:func:`segment_clear`). The shortest path between two points of the plane among
    convex polygons runs through their vertices, so in 2-D :meth:`waypoint` finds the shortest way
    (through the pushed-out corners) from each drone to its target, or that there is none; in 3-D a
    way through the corners, which may be longer than one over an edge.

    Args:
        low, high: [K, d] the boxes. clearance: δ_b (> 0). offset: the corners' push (≥ 1).
    """

    def __init__(self, low: torch.Tensor, high: torch.Tensor, clearance: float, offset: float = 1.1) -> None:
        if not clearance > 0 or not offset >= 1:
            raise ValueError(f"clearance must be > 0 and offset >= 1, got {clearance!r}, {offset!r}")
        self.low, self.high, self.clearance = low, high, float(clearance)
        d = low.shape[-1]
        corners = torch.tensor(list(itertools.product((0, 1), repeat=d)), dtype=torch.bool)  # [2^d, d]
        push = offset * self.clearance
        nodes = torch.where(corners, high.unsqueeze(-2) + push, low.unsqueeze(-2) - push).reshape(-1, d)  # [K·2^d, d]
        u = nodes.unsqueeze(-2)  # strictly inside some grown box (a corner on another's face stays)
        inside = ((u > low - clearance) & (u < high + clearance)).all(-1).any(-1)
        self.nodes = nodes[~inside]
        v = self.nodes.shape[0]
        a, b = self.nodes.unsqueeze(1).expand(v, v, d), self.nodes.unsqueeze(0).expand(v, v, d)
        length = (a - b).norm(dim=-1)
        table = torch.where(segment_clear(a, b, low, high, self.clearance), length, torch.full_like(length, math.inf))
        for k in range(v):  # Floyd–Warshall: a few dozen corners
            table = torch.minimum(table, table[:, k:k + 1] + table[k:k + 1, :])
        #: [V, V] shortest corner-to-corner lengths (inf: not connected)
        self.table = table
        self._copies: Dict[tuple, tuple] = {}

    def _tensors(self, dtype, device) -> tuple:
        """(low, high, nodes, table) in ``dtype`` on ``device`` (kept: the hot path asks every step)."""
        key = (dtype, torch.device(device))
        if key not in self._copies:
            self._copies[key] = tuple(x.to(dtype=dtype, device=device) for x in (self.low, self.high, self.nodes, self.table))
        return self._copies[key]

    def lift(self, point: torch.Tensor) -> torch.Tensor:
        """Points [..., N, d] moved out of the grown boxes they lie in (a drone that rounds a corner closer than
        the grown box, as the shield allows): along the axis of their largest gap to the box, to its grown face."""
        low, high = self._tensors(point.dtype, point.device)[:2]
        off = -box_offset(point, low, high)  # p − q_k [..., N, K, d]
        gap = off.abs().amax(-1)  # the L∞ distance [..., N, K]
        inside = (gap < self.clearance) & (gap > 0)
        if not bool(inside.any()):
            return point
        axis = torch.nn.functional.one_hot(off.abs().argmax(-1), point.shape[-1]).to(point.dtype)
        push = axis * off.sign() * (1.001 * self.clearance - gap).unsqueeze(-1)
        return point + (push * inside.unsqueeze(-1)).sum(-2)

    def waypoint(self, position: torch.Tensor, target: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(waypoint [..., N, d], length [..., N]): where each drone flies next on its shortest way to its
        target (the target itself when in sight, and when no way is found), and that way's length (inf: none)."""
        c = self.clearance
        lo, hi, node, table = self._tensors(position.dtype, position.device)
        if node.shape[0] == 0:  # no corner outside the others' grown boxes: only the straight way
            direct = segment_clear(position, target, lo, hi, c)
            straight = (target - position).norm(dim=-1)
            return target, torch.where(direct, straight, torch.full_like(straight, math.inf))
        position = self.lift(position)
        direct = segment_clear(position, target, lo, hi, c)
        nodes = node.expand(*position.shape[:-1], *node.shape)  # [..., N, V, d]
        near = (nodes - position.unsqueeze(-2)).norm(dim=-1)
        far = (nodes - target.unsqueeze(-2)).norm(dim=-1)
        inf = torch.full_like(near, math.inf)
        near = torch.where(segment_clear(position.unsqueeze(-2).expand_as(nodes), nodes, lo, hi, c), near, inf)
        far = torch.where(segment_clear(target.unsqueeze(-2).expand_as(nodes), nodes, lo, hi, c), far, inf)
        via = (table + far.unsqueeze(-2)).amin(-1) + near  # [..., N, V]: first corner a, then the table, then t
        length, first = via.min(-1)
        straight = (target - position).norm(dim=-1)
        length = torch.where(direct, straight, length)
        use = (~direct & torch.isfinite(length)).unsqueeze(-1)
        return torch.where(use, node[first], target), length


@functools.lru_cache(maxsize=32)
def building_graph(buildings: Tuple[Tuple[float, ...], ...], dim: int, clearance: float) -> BuildingGraph:
    """The :class:`BuildingGraph` of a scene's buildings (cached: a scene's buildings never change)."""
    return BuildingGraph(*building_bounds(buildings, dim, torch.float64), clearance)
