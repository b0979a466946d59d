"""The shortest way round discs: a visibility graph on polygons that contain them (2-D).

The local rule of :mod:`safe_torchrl.envs.route` turns at the edge of the blocking cluster nearest to
the target's direction. It is cheap and needs no plan. It also has no memory and no view past the
cluster in front of it. Where a second cluster stands behind the first, or where the target sits in
a pocket that opens away from the drone, the nearer edge can be the wrong side. The drone then
flies to it, turns back when the other side comes nearer, and dithers until the episode ends. A
drone that goes round the long way runs out of time in the same way. ``planner="graph"`` makes the
route the first leg of a shortest path instead.

For one drone at p with target t, and discs (centres c_k, radii r_k):

1. Each disc is shrunk to ‖p − c_k‖ and to ‖t − c_k‖ where that is smaller than r_k, as the local
   rule shrinks it to the target: neither end of the way is ever inside a disc.
2. Each disc is replaced by the regular polygon with ``sides`` vertices v_kj = c_k + R_k·(cos 2πj/s,
   sin 2πj/s), with R_k = r_k / cos(π/s). Its edges are tangent to the disc, so the polygon contains
   it. A vertex inside another disc is dropped, so discs that overlap leave no way between them.
3. The nodes are p, t and the vertices that are kept. Two nodes see each other when the segment
   between them passes no disc closer than its radius. The edges at p and t are the exception:
   a disc whose polygon holds p (or t) counts with its inscribed radius r_k·cos(π/s) for them. The
   end of the way lies between the disc and the polygon there, and it must still see the polygon's
   corners next to it.
4. A shortest way round convex bodies bends only at corners where both its legs support the body,
   so a leg between two corners is a candidate only where it lies within π/s of each corner's
   tangent. The legs at p and t are always candidates.
5. The shortest path from p to t in this graph is found by Bellman–Ford towards t. The route is
   the unit direction from p to the first node of that path, and f̂ where t is in view.

Every leg of the path keeps out of every disc, except that the legs at p and t may cut a disc whose
polygon holds that end, down to its inscribed radius r_k·cos(π/s): 7.6 % of r_k at the default
``sides = 8``. A drone plans again from where it is at every step, so along a polygon it may aim
that deep into the disc. The discs are the shield's safety distances, and the shield keeps the
drone out of them. The path is at most 1/cos(π/s) = 1.082 times the true shortest way round the
discs. Where the graph has no path (t is shut in by discs), ``found`` is False and the caller keeps
the local rule's direction.

Only the drones whose straight way is blocked build a graph. Each graph has M = 2 + K·s nodes, so
it costs O(M²) for the candidates, O(K) per candidate leg, and O(M²) per Bellman–Ford round. That
suits the few nearest discs of a small scene, and ``DroneScenario(route_planner="auto")`` uses it only
there. A swarm's hundreds of bodies keep the local rule.

On CPU, float32 inputs without a gradient go to a compiled twin (``disc_graph.c``, built with the
QP kernel by :mod:`safe_torchrl.safety.native`): each drone's graph on its own, searched by Dijkstra
from t, every value computed with torch's operations in torch's order, so that it returns the torch
path's bits (the tests compare them on scenes built for ties and edges). Other dtypes and devices,
inputs that are not finite, and calls that ask for a gradient take the torch path below;
``SAFE_TORCHRL_NATIVE=0`` or ``native.disabled()`` send every call there.
"""

from __future__ import annotations

import functools
import math

import torch

__all__ = ["shortest_way", "GRAPH_SIDES"]


#: Vertices of the polygon round each disc. With 8 the ends of the way cut a disc by at most 7.6 % of
#: its radius, and a path is at most 8.2 % longer than the way round the discs themselves.
GRAPH_SIDES = 8

# The method's tolerances, in one place for the torch path below and its compiled twin (which must use the same
# values to give the same bits): a distance within KEEP of a radius counts as clear of it; a leg supports a
# corner within SUPPORT_EPS of sin(π/s) plus LEG_EPS km; a node within ON_NODE km of p is where p stands;
# TINY and TINY_SQ keep norms and squared lengths off zero.
KEEP, SUPPORT_EPS, LEG_EPS, ON_NODE, TINY, TINY_SQ = 1 - 1e-6, 1e-6, 1e-9, 1e-6, 1e-12, 1e-18


def shortest_way(position: torch.Tensor, target: torch.Tensor, centre: torch.Tensor, size: torch.Tensor,
                 sides: int = GRAPH_SIDES) -> "tuple[torch.Tensor, torch.Tensor]":
    """(direction [..., 2], found [...]): the unit direction of the first leg of a shortest way from
    ``position`` to ``target`` ([..., 2] each) round the discs ``centre`` [..., K, 2] and ``size``
    [..., K] (module docstring). ``direction`` is the target's direction where ``found`` is False.

    Examples:
        >>> import torch
        >>> p, t = torch.tensor([0.0, 0.0]), torch.tensor([2.0, 0.0])
        >>> discs = torch.tensor([[1.0, 0.1]])  # one disc, a little above the straight line
        >>> way, found = shortest_way(p, t, discs, torch.tensor([0.3]))
        >>> bool(found), bool(way[1] < 0)  # round its lower side, the shorter one
        (True, True)
    """
    if position.shape[-1] != 2 or target.shape != position.shape:
        raise ValueError(f"position and target must be [..., 2] of one shape, got {tuple(position.shape)} "
                         f"and {tuple(target.shape)}")
    if centre.shape[:-1] != size.shape or centre.shape[:-2] != position.shape[:-1] or centre.shape[-1] != 2:
        raise ValueError(f"centre must be [..., K, 2] and size [..., K] over position's batch, got "
                         f"{tuple(centre.shape)} and {tuple(size.shape)}")
    if not (isinstance(sides, int) and sides >= 3):
        raise ValueError(f"sides must be an int >= 3, got {sides!r}")
    batch, k = position.shape[:-1], centre.shape[-2]
    if k and _native_ok(position, target, centre, size):
        from safe_torchrl.safety import native

        cos, sin = math.cos(math.pi / sides), math.sin(math.pi / sides)
        direction, found = native.shortest_way(
            position.reshape(-1, 2), target.reshape(-1, 2), centre.reshape(-1, k, 2), size.reshape(-1, k),
            _corners(sides, torch.float32, position.device), (cos, sin + SUPPORT_EPS, KEEP, TINY, TINY_SQ, ON_NODE, LEG_EPS))
        return direction.reshape(*batch, 2), found.reshape(batch)
    offset = target - position
    straight = (offset / offset.norm(dim=-1, keepdim=True).clamp_min(TINY)).reshape(-1, 2)
    direction, found = straight.clone(), torch.ones(straight.shape[0], dtype=torch.bool, device=position.device)
    if k == 0:
        return direction.reshape(*batch, 2), found.reshape(batch)
    p, t = position.reshape(-1, 1, 2), target.reshape(-1, 1, 2)
    c, r = centre.reshape(-1, k, 2), size.reshape(-1, k)
    to_p, to_t = (c - p).norm(dim=-1), (c - t).norm(dim=-1)  # [B, K]
    r = torch.minimum(r, torch.minimum(to_p, to_t))
    cos = math.cos(math.pi / sides)
    near_p, near_t = to_p < r / cos, to_t < r / cos  # [B, K]: the discs whose polygon holds p, t
    # only the drones whose straight way is blocked need the graph (the route is f̂ for the others)
    radius = torch.where(near_p | near_t, r * cos, r) * KEEP
    blocked = (_segment_gap(p.squeeze(1), (t - p).squeeze(1), c) < radius).any(-1)
    rows = blocked.nonzero().squeeze(-1)
    if rows.numel():
        way, ok = _plan(p[rows], t[rows], c[rows], r[rows], near_p[rows], near_t[rows], sides)
        direction[rows] = torch.where(ok.unsqueeze(-1), way, direction[rows])
        found[rows] = ok
    return direction.reshape(*batch, 2), found.reshape(batch)


def _native_ok(*tensors) -> bool:
    """Whether the compiled twin (``disc_graph.c``) takes this call: float32 CPU tensors, finite, no gradient
    asked for (it returns the torch path's bits, but no graph), and the kernel built."""
    if any(x.dtype != torch.float32 or x.device.type != "cpu" for x in tensors):
        return False
    if torch.is_grad_enabled() and any(x.requires_grad for x in tensors):
        return False
    from safe_torchrl.safety import native

    return native.route_available() and all(bool(torch.isfinite(x).all()) for x in tensors)


def _segment_gap(a: torch.Tensor, step: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """Distance [E, K] from each disc centre [E, K, 2] to the segment a + σ·step, σ ∈ [0, 1] (a, step [E, 2])."""
    a, step = a.unsqueeze(-2), step.unsqueeze(-2)
    sigma = (((centre - a) * step).sum(-1) / step.square().sum(-1).clamp_min(TINY_SQ)).clamp(0, 1)
    return (a + sigma.unsqueeze(-1) * step - centre).norm(dim=-1)


@functools.lru_cache(maxsize=None)
def _corners(sides: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The unit corners [s, 2] of the regular s-gon, at angles 2πj/s."""
    angle = torch.arange(sides, dtype=torch.float64) * (2 * math.pi / sides)
    return torch.stack([angle.cos(), angle.sin()], -1).to(dtype=dtype, device=device)


def _plan(p, t, c, r, near_p, near_t, sides):
    """The graph's first leg for drones whose straight way is blocked: (direction [B, 2], meaningful where
    found [B]); ``near_p``, ``near_t`` [B, K]: the discs whose polygon holds p, t."""
    bsz, k = c.shape[:2]
    cos, sin = math.cos(math.pi / sides), math.sin(math.pi / sides)
    corner = _corners(sides, p.dtype, p.device)  # [s, 2]
    vertex = c.unsqueeze(-2) + (r / cos)[..., None, None] * corner  # [B, K, s, 2]
    nodes = torch.cat([p, t, vertex.reshape(bsz, k * sides, 2)], 1)  # [B, M, 2]: p, t, then disc k's at 2 + k·s + j
    m = nodes.shape[1]
    # a vertex inside another disc is dropped (its own disc is at R_k > r_k from it)
    kept = ((nodes.unsqueeze(-2) - c.unsqueeze(-3)).norm(dim=-1) >= r.unsqueeze(-2) * KEEP).all(-1)

    # A shortest way round convex bodies leaves each corner it bends at along a line that supports the body
    # there. At a corner of a regular s-gon the supporting lines are those within π/s of the tangent, so
    # |leg · u| ≤ ‖leg‖·sin(π/s), u the corner's radial unit. Only such legs between corners are tested
    # against the discs, and every leg at p or t (which may lie inside a polygon, between it and its disc).
    leg = nodes.unsqueeze(-3) - nodes.unsqueeze(-2)  # [B, M, M, 2]: from node i to node j
    length = leg.norm(dim=-1)
    radial = torch.cat([corner.new_zeros(2, 2), corner.repeat(k, 1)], 0)  # [M, 2]
    slack = length * (sin + SUPPORT_EPS) + LEG_EPS
    support = ((leg * radial.unsqueeze(-2)).sum(-1).abs() <= slack) & ((leg * radial).sum(-1).abs() <= slack)
    end = torch.zeros(m, dtype=torch.bool, device=p.device)
    end[:2] = True
    candidate = (support | end.unsqueeze(-1) | end) & kept.unsqueeze(-1) & kept.unsqueeze(-2)
    candidate &= ~torch.eye(m, dtype=torch.bool, device=p.device)
    row, i, j = candidate.nonzero(as_tuple=True)

    # disc k's test radius for a leg: r_k, or its inscribed radius for the legs at p (or t) where p (or t) is
    # inside its polygon
    radius = r[row]
    for at, near in ((0, near_p), (1, near_t)):
        radius = torch.where(((i == at) | (j == at)).unsqueeze(-1) & near[row], radius.minimum(radius * cos), radius)
    seen = (_segment_gap(nodes[row, i], leg[row, i, j], c[row]) >= radius * KEEP).all(-1)
    weight = torch.full((bsz, m, m), math.inf, dtype=p.dtype, device=p.device)
    weight[row[seen], i[seen], j[seen]] = length[row[seen], i[seen], j[seen]]

    # Bellman–Ford towards t: to_go[i] = min_j weight[i, j] + to_go[j], checked for a fixed point every 4 rounds
    to_go = weight[:, :, 1].clone()
    to_go[:, 1] = 0
    for _ in range(0, m, 4):
        last = to_go
        for _ in range(4):
            to_go = torch.minimum(to_go, (weight + to_go.unsqueeze(-2)).min(-1).values)
        if torch.equal(last, to_go):
            break
    # the first node of the way from p: not p itself, nor a node p already stands on
    via = (weight[:, 0] + to_go).masked_fill(length[:, 0] < ON_NODE, math.inf)
    best = via.argmin(-1)
    found = torch.isfinite(via.gather(-1, best.unsqueeze(-1)).squeeze(-1))
    heading = nodes.gather(1, best.view(-1, 1, 1).expand(-1, 1, 2)).squeeze(1) - p.squeeze(1)
    return heading / heading.norm(dim=-1, keepdim=True).clamp_min(TINY), found
