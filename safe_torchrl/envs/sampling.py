"""Batched rejection sampling of initial scenes (paper §5.1: SI and UI initialisation).

Obstacles, then drones, then targets are drawn in three stages. A stage is sampled one of two
ways, chosen from the scene's numbers alone (so a scene always gets the same draw):

* *whole scenes* (small scenes, e.g. the paper's): ``candidates`` proposals of the whole stage
  per environment at once, keeping the first that satisfies every distance rule;
* *entity by entity* (crowded scenes, where a whole proposal is almost never valid: the expected
  number of valid whole proposals in the first ten rounds is below one): every entity drawn at
  once, then only the entities in conflict (too near a body of an earlier stage, or the later of
  two too near each other) drawn again, round after round.

The loops run over sampling rounds, never over environments or agents, and the all-pairs distance
checks run in blocks of at most :data:`BLOCK_BYTES`, so a swarm's sampling needs no N×N tensor. A
stage that finds no valid draw within ``scenario.max_sampling_rounds`` rounds raises, so an
impossible scene fails loudly instead of hanging.
"""

from __future__ import annotations

import math
from typing import Callable, Dict, Optional

import torch

from safe_torchrl.envs.buildings import box_distance
from safe_torchrl.envs.scenario import DroneScenario

__all__ = ["sample_scene", "sampling_bytes", "SceneSamplingError"]


class SceneSamplingError(RuntimeError):
    """No valid initial scene was found within the sampling budget."""


#: Bytes the distance block of one piece of all-pairs work may take (4 per distance, 2 for the
#: comparisons). Larger work is split into pieces, so a swarm's sampling stays within a few times this.
BLOCK_BYTES = 16 * 2**20


def _any_within(x: torch.Tensor, y: torch.Tensor, r: float, pairs: str = "all") -> torch.Tensor:
    """[..., K] bool: whether x_i [..., K, d] lies within ``r`` of some y_j [..., L, d] (batch dims
    broadcast), over the pairs ``"all"``, ``"distinct"`` (j ≠ i) or ``"earlier"`` (j < i), computed
    in blocks of batch entries and rows that keep the [.., L] distances within :data:`BLOCK_BYTES`.

    Split or not, every distance comes out bit-identical, so a scene's draw does not depend on the
    split (measured on CPU: cdist's matrix-product kernel rounds a block of ≥ 4 rows as it does the
    whole, while 1 or 2 rows take another kernel; hence row blocks of equal size, ≥ 4 rows each).
    """
    batch = torch.broadcast_shapes(x.shape[:-2], y.shape[:-2])
    (k, d), n_y = x.shape[-2:], y.shape[-2]
    out = torch.zeros(*batch, k, dtype=torch.bool, device=x.device)
    if k == 0 or n_y == 0:
        return out
    x = x.expand(*batch, k, d).reshape(-1, k, d)  # [P, K, d], as cdist flattens broadcast batches itself
    y = y.expand(*batch, n_y, d).reshape(-1, n_y, d)
    flat = out.view(-1, k)
    rows = min(k, max(8, BLOCK_BYTES // (6 * n_y)))
    blocks = -(-k // rows)
    entries = max(1, BLOCK_BYTES // (6 * n_y * rows))
    cols = torch.arange(n_y, device=x.device)
    for i, j in ((k * b // blocks, k * (b + 1) // blocks) for b in range(blocks)):
        ids = torch.arange(i, j, device=x.device).unsqueeze(-1)
        keep = None if pairs == "all" else (cols != ids) if pairs == "distinct" else (cols < ids)
        for e in range(0, x.shape[0], entries):
            near = torch.cdist(x[e:e + entries, i:j], y[e:e + entries]) <= r
            flat[e:e + entries, i:j] = (near if keep is None else near & keep).any(-1)
    return out


def _draw(
    scenario: DroneScenario,
    n_envs: int,
    count: int,
    edge: float,
    valid: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    what: str,
    generator: torch.Generator,
    candidates: int,
    device: torch.device,
    dtype: torch.dtype,
) -> torch.Tensor:
    """Draw ``count`` points per env, uniform in [edge, L - edge]^d, until ``valid`` accepts.

    ``valid(proposals, envs)`` maps proposals [len(envs), K, count, d] for the environments
    ``envs`` to a bool mask [len(envs), K]. Only environments still without a valid draw are
    sampled again, and K doubles every 10 fruitless rounds (up to 4096), so crowded scenes are
    found quickly and memory stays bounded.
    """
    d, span = scenario.dim, scenario.world_size - 2 * edge
    out = torch.empty(n_envs, count, d, device=device, dtype=dtype)
    todo = torch.arange(n_envs, device=device)
    for round_ in range(scenario.max_sampling_rounds):
        k = min(candidates * 2 ** (round_ // 10), max(candidates, 4096 // max(1, todo.numel() // 64)))
        props = edge + span * torch.rand(todo.numel(), k, count, d, generator=generator, device=device, dtype=dtype)
        ok = valid(props, todo)
        found = ok.any(dim=1)
        first = ok.to(torch.int8).argmax(dim=1)
        pick = props[torch.arange(todo.numel(), device=device), first]
        out[todo[found]] = pick[found]
        todo = todo[~found]
        if todo.numel() == 0:
            return out
    raise SceneSamplingError(
        f"could not place {what} for {todo.numel()} of {n_envs} environments in "
        f"{scenario.max_sampling_rounds} sampling rounds: the scene is too crowded "
        f"(n_drones={scenario.n_drones}, n_obstacles={scenario.n_obstacles}, world_size={scenario.world_size}, "
        f"init={scenario.init!r}); lower the counts or radii, or raise world_size"
    )


def _whole_scene_odds(scenario: DroneScenario, count: int, r_pair: Optional[float], fixed: int,
                      r_fixed: float, edge: float) -> float:
    """Roughly the chance that one uniform proposal of a whole stage is valid: each pair within
    its distance with probability (ball volume)/(world volume), independently."""
    span = max(scenario.world_size - 2 * edge, 1e-12)
    ball = math.pi if scenario.dim == 2 else 4.0 / 3.0 * math.pi
    frac = lambda r: min(ball * r**scenario.dim / span**scenario.dim, 1.0)  # noqa: E731
    log_p = 0.0
    for pairs, r in ((count * (count - 1) / 2 if r_pair else 0, r_pair or 0.0), (count * fixed, r_fixed)):
        if pairs:
            f = frac(r)
            if f >= 1.0:
                return 0.0
            log_p += pairs * math.log1p(-f)
    return math.exp(log_p)


def _draw_entities(scenario: DroneScenario, n_envs: int, count: int, edge: float, r_pair: Optional[float],
                   fixed: Optional[torch.Tensor], r_fixed: float, what: str, generator: torch.Generator,
                   device: torch.device, dtype: torch.dtype,
                   near_building: Optional[Callable[[torch.Tensor], torch.Tensor]] = None) -> torch.Tensor:
    """Draw ``count`` points per env, uniform in [edge, L − edge]^d, then redraw only those in conflict:
    within ``r_fixed`` of a point of ``fixed`` [n_envs, L, d], or within ``r_pair`` of an earlier point
    of their own stage (None: not checked), or too near a building (``near_building``: points [..., K, d]
    to [..., K] bool)."""
    d, span = scenario.dim, scenario.world_size - 2 * edge
    x = edge + span * torch.rand(n_envs, count, d, generator=generator, device=device, dtype=dtype)
    for _ in range(scenario.max_sampling_rounds):
        bad = torch.zeros(n_envs, count, dtype=torch.bool, device=device) if near_building is None \
            else near_building(x)
        if fixed is not None:
            bad |= _any_within(x, fixed, r_fixed)
        if r_pair is not None:
            bad |= _any_within(x, x, r_pair, "earlier")
        n_bad = int(bad.sum())
        if n_bad == 0:
            return x
        x[bad] = edge + span * torch.rand(n_bad, d, generator=generator, device=device, dtype=dtype)
    raise SceneSamplingError(
        f"could not place {what} for {int(bad.any(-1).sum())} of {n_envs} environments in "
        f"{scenario.max_sampling_rounds} sampling rounds of redrawing the ones in conflict: the scene is too crowded "
        f"(n_drones={scenario.n_drones}, n_obstacles={scenario.n_obstacles}, world_size={scenario.world_size}, "
        f"init={scenario.init!r}); lower the counts or radii, or raise world_size"
    )


def _stages(sc: DroneScenario):
    """(what, count, edge, r_pair, r_fixed) of the three stages, in order; the obstacles are the
    fixed bodies of the other two."""
    team = sc.team_safety_distance if sc.init == "safe" else None
    return (("obstacles", sc.n_obstacles, sc.obstacle_radius, 2 * sc.obstacle_radius, 0.0),
            ("drones", sc.n_drones, sc.drone_radius, team, sc.obstacle_safety_distance),
            ("targets", sc.n_drones, sc.drone_radius, sc.team_safety_distance, sc.obstacle_safety_distance))


def _whole_scenes(sc: DroneScenario, count, edge, r_pair, n_fixed, r_fixed, candidates) -> bool:
    """Whether a stage is drawn as whole scenes: a whole proposal stands a chance."""
    return 10 * candidates * _whole_scene_odds(sc, count, r_pair, n_fixed, r_fixed, edge) >= 1.0


def sampling_bytes(scenario: DroneScenario, n_envs: int, candidates: int = 32) -> int:
    """Rough peak memory of :func:`sample_scene` in float32, bytes: its largest stage's proposals
    (twice those of the first round: later rounds draw more per environment, for fewer of them)
    and four times their distance block (at most :data:`BLOCK_BYTES`; the allocator holds on to
    some of the blocks freed before: peak RSS growth measured up to 3.1 blocks)."""
    peak = 0
    for what, count, edge, r_pair, r_fixed in _stages(scenario):
        n_fixed = 0 if what == "obstacles" else scenario.n_obstacles
        whole = _whole_scenes(scenario, count, edge, r_pair, n_fixed, r_fixed, candidates)
        proposals = 2 * n_envs * (candidates if whole else 1)
        block = 4 * min(BLOCK_BYTES, 6 * proposals * count * max(count, n_fixed))
        peak = max(peak, 4 * proposals * (2 * count + n_fixed) * scenario.dim + block)
    return peak


def sample_scene(
    scenario: DroneScenario,
    n_envs: int,
    generator: torch.Generator,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    candidates: int = 32,
    obstacle_radius: Optional[torch.Tensor] = None,
) -> Dict[str, torch.Tensor]:
    """Sample ``n_envs`` initial scenes.

    Rules (distances between centres; δ are the scenario's safety distances):
      obstacles inside the world and not overlapping each other; drones and targets inside the
      world and farther than δ_o from every obstacle; targets farther than δ_t from each other;
      under ``init="safe"`` drones farther than δ_t from each other too. With buildings: obstacles
      farther than their radius from every building, drones and targets farther than δ_b in every
      coordinate; and a way round the buildings from every drone to its target
      (:class:`~safe_torchrl.envs.buildings.BuildingGraph`), whole scenes drawn again until there is.

    Returns a dict with ``position``, ``velocity`` (zeros), ``target`` [n_envs, N, d],
    ``obstacle_position`` [n_envs, M, d] and ``obstacle_radius`` [n_envs, M].
    """
    sc, device = scenario, torch.device(device)
    kw = dict(generator=generator, candidates=candidates, device=device, dtype=dtype)
    if obstacle_radius is None:
        obstacle_radius = torch.full((n_envs, sc.n_obstacles), sc.obstacle_radius, device=device, dtype=dtype)

    low, high = sc.building_bounds(dtype, device) if sc.buildings else (None, None)

    def stage(n_envs, what, count, edge, r_pair, r_fixed, fixed=None, r_building=0.0, ord=2):
        """One stage, whole scenes where a whole proposal stands a chance, else entity by entity."""
        n_fixed = 0 if fixed is None else fixed.shape[-2]
        near = None if low is None else lambda x: (box_distance(x, low, high, ord) <= r_building).any(-1)  # noqa: E731
        if _whole_scenes(sc, count, edge, r_pair, n_fixed, r_fixed, candidates):
            def valid(x: torch.Tensor, envs: torch.Tensor) -> torch.Tensor:
                bad = torch.zeros(x.shape[:2], dtype=torch.bool, device=x.device) if near is None \
                    else near(x).any(-1)
                if fixed is not None:
                    bad |= _any_within(x, fixed[envs, None], r_fixed).any(-1)
                if r_pair is not None:
                    bad |= _any_within(x, x, r_pair, "distinct").any(-1)
                return ~bad
            return _draw(sc, n_envs, count, edge, valid, what, **kw)
        return _draw_entities(sc, n_envs, count, edge, r_pair, fixed, r_fixed, what, generator, device, dtype, near)

    obstacle_rules, drone_rules, target_rules = _stages(sc)
    clear = sc.building_safety_distance

    def draw(n: int):
        obstacles = stage(n, *obstacle_rules, r_building=sc.obstacle_radius)
        # drones and targets outside the buildings grown by δ_b in every coordinate, where the way round starts
        return obstacles, stage(n, *drone_rules, fixed=obstacles, r_building=clear, ord=math.inf), \
            stage(n, *target_rules, fixed=obstacles, r_building=clear, ord=math.inf)

    obstacles, position, target = draw(n_envs)
    if low is not None:  # redraw the scenes where the buildings cut some drone off its target
        graph = sc.building_graph()
        todo = torch.arange(n_envs, device=device)
        for _ in range(sc.max_sampling_rounds):
            ok = torch.isfinite(graph.waypoint(position[todo], target[todo])[1]).all(-1)
            todo = todo[~ok]
            if todo.numel() == 0:
                break
            again = draw(todo.numel())
            for out, new in zip((obstacles, position, target), again):
                out[todo] = new
        else:
            raise SceneSamplingError(
                f"could not draw, for {todo.numel()} of {n_envs} environments in {sc.max_sampling_rounds} rounds, a scene "
                f"where every drone can reach its target: the buildings cut the world apart (buildings={sc.buildings}); "
                "widen the streets between them or lower the radii")
    return {
        "position": position,
        "velocity": torch.zeros_like(position),
        "target": target,
        "obstacle_position": obstacles,
        "obstacle_radius": obstacle_radius,
    }
