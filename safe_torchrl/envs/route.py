"""Which way round: each drone's direction along a route past the cluster that blocks its way.

A drone whose target lies behind two obstacles that stand closer than it can pass between sees,
in the heading frame, "target straight ahead" — and a greedy push there ends in the pocket
between them, held at a vertex of its safe set (``benchmarks/probe_held.py``). The geometry that
says "go round the left end of that wall" is in the observation, but a small MLP has to learn it
from reward alone. ``route_direction`` computes it, cheaply and from the state keys only, so it
can be part of the observation (``observation="route"``).

For drone i at p with target t, and discs (centre c_k, radius r_k: the obstacles, and with
``team_radius`` the teammates, each with its safety distance in the observation):

1. A disc (shrunk to ‖t − c_k‖ if that is smaller than r_k, so that it never covers the
   target) *blocks* when its centre is ahead (c_k − p)·f̂ > 0 and the segment p→t passes closer
   than r_k to it (f̂ the unit direction to the target).
2. The nearest blocking disc (smallest distance along the segment) and every disc chained to it
   by overlap (centre distance < r_k + r_l: no gap the drone fits through) form the *cluster*.
3. Seen from p, in the plane spanned by f̂ and the nearest blocking centre, each cluster disc
   covers the arc of directions φ_k ± asin(r_k / ‖c_k − p‖) (φ_k relative to f̂; in 3-D the disc
   is the sphere's cut with that plane). The route turns f̂ by the smallest angle that leaves
   the union of these arcs, taken on the circle (a cluster may wrap round behind the drone):
   the arc edge nearest to 0 that lies in no other arc. A drone enclosed on every side keeps f̂.
4. Nothing blocks: the route is f̂.

The turn is continuous where the segment stops being blocked (the edge is then at angle 0), and
the side chosen is self-reinforcing: moving towards the nearer edge makes it nearer. It is a
local rule (like the tangent-bug planner), not a shortest path, and teammates are taken where
they are now. ``planner="graph"`` (2-D, the default of small planar scenes: ``DroneScenario.route_planner``)
flies the first leg of a shortest way round the same discs instead (:mod:`safe_torchrl.envs.disc_graph`),
and keeps this rule only where the graph finds no way. With teammates the route also goes round a teammate parked at its target beside an
obstacle — the other vertex a greedy drone is held at. ``benchmarks/bench_baseline.py`` measures a
hand-written controller that follows it under the shield against one that flies straight at the
target (docs/benchmarks.md).
"""

from __future__ import annotations

import math

import torch

from safe_torchrl.envs.disc_graph import shortest_way
from safe_torchrl.envs.dynamics import rolled
from safe_torchrl.envs.frames import heading_frame

__all__ = ["route_direction", "PLANNERS", "check_planner"]


#: The route looks at each drone's this many nearest discs (obstacles and teammates, by the distance to
#: their surface): every disc of every shipped scene, and of the swarm transfer's scenes up to 24 drones
#: (39 discs), and in larger swarms a cost of O(N·k²) per step where all the discs would cost O(N³).
ROUTE_DISCS = 64

#: ``planner="graph"`` plans round each drone's this many nearest discs (a graph of GRAPH_DISCS · 8 + 2 nodes
#: per drone): every disc of the default scene (2 obstacles and 2 teammates) and of the 6-drone scene.
GRAPH_DISCS = 12

#: The ways the route is found: ``planner`` of :func:`route_direction`.
PLANNERS = ("local", "graph")


def check_planner(planner, name: str = "planner") -> str:
    """``planner`` if it is one of :data:`PLANNERS`, else a ValueError naming ``name``."""
    if planner not in PLANNERS:
        raise ValueError(f"{name} must be 'local' or 'graph', got {planner!r}")
    return planner


def _nearest(position, centre, size, k):
    """Each drone's k nearest discs by the distance to their surface (all of them where there are no more)."""
    if centre.shape[-2] <= k:
        return centre, size
    surface = (centre - position.unsqueeze(-2)).norm(dim=-1) - size
    keep = surface.topk(k, dim=-1, largest=False).indices
    return centre.gather(-2, keep.unsqueeze(-1).expand(*keep.shape, centre.shape[-1])), size.gather(-1, keep)


def route_direction(position: torch.Tensor, target: torch.Tensor, obstacle_position: torch.Tensor,
                    radius: float, frame: "torch.Tensor | None" = None,
                    team_radius: "float | None" = None, max_discs: "int | None" = None,
                    graph=None, planner: str = "local") -> torch.Tensor:
    """Unit route direction [..., N, d] in world coordinates (module docstring).

    Args:
        position, target: [..., N, d] drones and their own targets.
        obstacle_position: [..., M, d] obstacle centres.
        radius: r of every obstacle disc, km (safety distance plus clearance), > 0.
        frame: :func:`~safe_torchrl.envs.heading_frame` of (position, target), when the caller has it.
        team_radius: None (obstacles only), or each teammate is a disc of this radius too.
        max_discs: the route considers each drone's this many nearest discs (by surface distance; default
            :data:`ROUTE_DISCS`); a cluster that reaches beyond them is cut there.
        graph: None, or a :class:`~safe_torchrl.envs.buildings.BuildingGraph` of the buildings: the route then
            heads for the next corner of the shortest way round them instead of the target, and goes
            round the discs on the way there.
        planner: "local" (the rule of the module docstring) or "graph" (2-D: the first leg of a shortest way
            round the discs, :func:`~safe_torchrl.envs.disc_graph.shortest_way`, which reads each drone's
            :data:`GRAPH_DISCS` nearest discs; where it finds no way, the local rule's direction).

    Examples:
        >>> import torch
        >>> p, t = torch.tensor([[0.0, 0.0]]), torch.tensor([[2.0, 0.0]])
        >>> wall = torch.tensor([[1.0, -0.05], [1.0, 0.55]])  # two discs that overlap, below the axis mostly
        >>> route_direction(p, t, wall, radius=0.4)  # round their lower end: turns right
        tensor([[ 0.8956, -0.4448]])
    """
    if position.shape != target.shape:
        raise ValueError(f"position and target must share a shape, got {tuple(position.shape)} and {tuple(target.shape)}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius!r}")
    if team_radius is not None and not team_radius > 0:
        raise ValueError(f"team_radius must be None or > 0, got {team_radius!r}")
    check_planner(planner)
    if planner == "graph" and position.shape[-1] != 2:
        raise ValueError("planner='graph' is 2-D only; a 3-D route uses planner='local'")
    if frame is None:
        frame = heading_frame(position, target)  # rows e1 = f̂, e2 (e3)
    n = position.shape[-2]
    centre = obstacle_position.unsqueeze(-3).expand(*position.shape[:-1], *obstacle_position.shape[-2:])
    size = torch.full(centre.shape[:-1], float(radius), dtype=position.dtype, device=position.device)
    if team_radius is not None and n > 1:
        team = rolled(position)[..., 1:, :]  # [..., N, N−1, d]
        centre = torch.cat([centre, team], -2)
        size = torch.cat([size, torch.full(team.shape[:-1], float(team_radius), dtype=size.dtype, device=size.device)], -1)
    k = ROUTE_DISCS if max_discs is None else int(max_discs)
    if k < 1:
        raise ValueError(f"max_discs must be >= 1, got {max_discs!r}")
    centre, size = _nearest(position, centre, size, k)  # a top-k over [..., N, K] instead of a K × K link per drone
    if graph is not None:  # round the buildings: the next corner of the way stands in for the target
        target = graph.waypoint(position, target)[0]
        frame = heading_frame(position, target)
    if planner == "local":
        return _route(position, target, centre, size, frame)
    way, found = shortest_way(position, target, *_nearest(position, centre, size, GRAPH_DISCS))
    if found.all():  # the local rule only where the graph finds no way
        return way
    return torch.where(found.unsqueeze(-1), way, _route(position, target, centre, size, frame))


def _route(position, target, centre, size, frame):
    """The route for per-drone discs: centres [..., N, K, d], radii [..., N, K]."""
    f_hat = frame[..., 0, :]
    m = centre.shape[-2]
    if m == 0:
        return f_hat
    offset = target - position
    reach = (offset * f_hat).sum(-1, keepdim=True)  # ‖t − p‖ [..., N, 1]
    rel = centre - position.unsqueeze(-2)  # c_k − p [..., N, K, d]
    along = (rel * f_hat.unsqueeze(-2)).sum(-1)  # [..., N, K]
    closest = rel - along.clamp(min=0).minimum(reach).unsqueeze(-1) * f_hat.unsqueeze(-2)
    # a disc never covers the target: shrunk to pass through it when the target is within r
    # (targets keep only the safety distance from obstacles), or no route would ever arrive
    target_gap = (centre - target.unsqueeze(-2)).norm(dim=-1)  # [..., N, K]
    r = torch.minimum(target_gap, size)
    # (a centre that projects beyond the target is nearest to the target itself, which it never covers)
    blocking = (along > 0) & (along < reach) & (closest.norm(dim=-1) < r)
    blocked = blocking.any(-1)  # [..., N]

    # the plane of the turn: f̂ and the nearest blocking centre's perpendicular part (e2 when
    # that centre lies on the segment, and always in 2-D, where e2 spans the rest of the plane)
    nearest = along.masked_fill(~blocking, math.inf).argmin(-1, keepdim=True)  # [..., N, 1]
    nearest_rel = rel.gather(-2, nearest.unsqueeze(-1).expand(*nearest.shape, rel.shape[-1])).squeeze(-2)
    perp = nearest_rel - (nearest_rel * f_hat).sum(-1, keepdim=True) * f_hat
    perp_norm = perp.norm(dim=-1, keepdim=True)
    normal = frame[..., 1, :]
    if position.shape[-1] == 3:
        normal = torch.where(perp_norm > 1e-6, perp / perp_norm.clamp_min(1e-12), normal)

    x, y = along, (rel * normal.unsqueeze(-2)).sum(-1)  # in-plane coordinates [..., N, K]
    out_of_plane = (rel.square().sum(-1) - x.square() - y.square()).clamp(min=0)
    cut = (r * r - out_of_plane).clamp(min=0).sqrt()  # radius of the disc's cut with the plane
    present = cut > 0
    # discs chained by overlap (in the plane) to the nearest blocking one
    gap = torch.stack([x, y], -1)
    link = (torch.cdist(gap, gap) < cut.unsqueeze(-1) + cut.unsqueeze(-2)) & present.unsqueeze(-1) & present.unsqueeze(-2)
    member = _cluster(link, nearest)  # [..., N, K]
    if m > SQUARING_MAX:  # only the cluster's discs take part from here on: keep those, in their order
        size = max(1, int(member.sum(-1).max()))
        keep = torch.argsort((~member).to(torch.uint8), dim=-1, stable=True)[..., :size]
        x, y, cut, member = (v.gather(-1, keep) for v in (x, y, cut, member))

    # the smallest turn to a direction no cluster disc covers: an arc's edge that lies in no other
    # arc (a cluster can wrap round behind the drone, so the union is taken on the circle)
    angle = torch.atan2(y, x)
    half = torch.asin((cut / torch.sqrt(x.square() + y.square()).clamp_min(1e-12)).clamp(max=1.0))
    edge = _wrap(torch.cat([angle - half, angle + half], -1))  # [..., N, 2K]
    inside = (_wrap(edge.unsqueeze(-1) - angle.unsqueeze(-2)).abs() < half.unsqueeze(-2) - 1e-6) & member.unsqueeze(-2)
    free = member.repeat(*([1] * (member.dim() - 1)), 2) & ~inside.any(-1)
    score = edge.abs().masked_fill(~free, math.inf)
    best = score.argmin(-1, keepdim=True)
    turn = edge.gather(-1, best).squeeze(-1)
    # enclosed on every side (no free edge), or nothing blocks: straight at the target
    turn = torch.where(blocked & free.any(-1), turn, torch.zeros_like(turn)).unsqueeze(-1)
    return turn.cos() * f_hat + turn.sin() * normal


#: Above this many discs per drone the cluster is grown from the nearest disc instead of by squaring
#: the link matrix (the same set, at O(K²) per growth step instead of O(K³ log K)), and the arcs are
#: compared among the cluster's discs only (the others never count).
SQUARING_MAX = 16


def _cluster(link: torch.Tensor, nearest: torch.Tensor, squaring: "bool | None" = None) -> torch.Tensor:
    """[..., N, K] bool: the discs chained to disc ``nearest`` [..., N, 1] by the symmetric overlap
    relation ``link`` [..., N, K, K] (which holds on the diagonal of every disc present).

    Reachability from ``nearest`` in the graph of ``link``, computed either as the transitive closure
    (⌈log₂ K⌉ squarings, paths up to 2^⌈log₂ K⌉ ≥ K links, no host sync: cheap for a few discs) or by
    growing the set one link at a time until it stops changing (at most K − 1 steps of O(K²), one
    host sync each: what a swarm's hundreds of discs need). Both give the same set; ``squaring``
    None picks by K (:data:`SQUARING_MAX`).
    """
    m = link.shape[-1]
    pick = nearest.unsqueeze(-1).expand(*nearest.shape, m)
    if squaring if squaring is not None else m <= SQUARING_MAX:
        chained = link.to(torch.float32)  # 0/1 entries: the products count paths exactly
        for _ in range(max(1, math.ceil(math.log2(max(m, 2))))):
            chained = ((chained @ chained) > 0).to(torch.float32)
        return chained.gather(-2, pick).squeeze(-2) > 0
    weights = link.to(torch.float32)
    member = link.gather(-2, pick).squeeze(-2)  # one link from the nearest disc (itself included)
    while True:
        grown = member | ((member.to(torch.float32).unsqueeze(-2) @ weights).squeeze(-2) > 0)
        if torch.equal(grown, member):
            return member
        member = grown


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    """Angles into [−π, π)."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi
