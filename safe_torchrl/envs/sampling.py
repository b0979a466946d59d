"""Batched rejection sampling of initial scenes (paper §5.1: SI and UI initialisation).

Obstacles, then drones, then targets are drawn in three stages. A stage is sampled one of two
ways, chosen from the scene's numbers alone (so a scene always gets the same draw):

* *whole scenes* (small scenes, e.g. the paper's): ``candidates`` proposals of the whole stage
  per environment at once, keeping the first that satisfies every distance rule;
* *entity by entity* (crowded scenes, where a whole proposal is almost never valid: the expected
  number of valid whole proposals in the first ten rounds is below one): every entity drawn at
  once, then only the entities in conflict (too near a body of an earlier stage, or the later of
  two too near each other) drawn again, round after round.

The loops run over sampling rounds, never over environments or agents. A stage that finds no
valid draw within ``scenario.max_sampling_rounds`` rounds raises, so an impossible scene fails
loudly instead of hanging.
"""

from __future__ import annotations

import math
from typing import Callable, Dict, Optional

import torch

from safe_torchrl.envs.scenario import DroneScenario

__all__ = ["sample_scene", "SceneSamplingError"]


class SceneSamplingError(RuntimeError):
    """No valid initial scene was found within the sampling budget."""


def _min_pairwise_distance(x: torch.Tensor) -> torch.Tensor:
    """Smallest distance between distinct entities. x: [..., K, d] -> [...] (inf when K < 2)."""
    if x.shape[-2] < 2:
        return x.new_full(x.shape[:-2], float("inf"))
    dist = torch.cdist(x, x)
    eye = torch.eye(x.shape[-2], dtype=torch.bool, device=x.device)
    return dist.masked_fill(eye, float("inf")).amin(dim=(-1, -2))


def _min_cross_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Smallest distance between an entity of x [..., K, d] and one of y [..., L, d]."""
    if x.shape[-2] == 0 or y.shape[-2] == 0:
        return x.new_full(x.shape[:-2], float("inf"))
    return torch.cdist(x, y).amin(dim=(-1, -2))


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
                   device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """Draw ``count`` points per env, uniform in [edge, L − edge]^d, then redraw only those in conflict:
    within ``r_fixed`` of a point of ``fixed`` [n_envs, L, d], or within ``r_pair`` of an earlier point
    of their own stage (None: not checked)."""
    d, span = scenario.dim, scenario.world_size - 2 * edge
    x = edge + span * torch.rand(n_envs, count, d, generator=generator, device=device, dtype=dtype)
    earlier = torch.ones(count, count, dtype=torch.bool, device=device).tril(-1)  # [i, j]: j < i
    for _ in range(scenario.max_sampling_rounds):
        bad = torch.zeros(n_envs, count, dtype=torch.bool, device=device)
        if fixed is not None and fixed.shape[-2] > 0:
            bad |= (torch.cdist(x, fixed) <= r_fixed).any(-1)
        if r_pair is not None and count > 1:
            bad |= ((torch.cdist(x, x) <= r_pair) & earlier).any(-1)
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
      under ``init="safe"`` drones farther than δ_t from each other too.

    Returns a dict with ``position``, ``velocity`` (zeros), ``target`` [n_envs, N, d],
    ``obstacle_position`` [n_envs, M, d] and ``obstacle_radius`` [n_envs, M].
    """
    sc, device = scenario, torch.device(device)
    kw = dict(generator=generator, candidates=candidates, device=device, dtype=dtype)
    if obstacle_radius is None:
        obstacle_radius = torch.full((n_envs, sc.n_obstacles), sc.obstacle_radius, device=device, dtype=dtype)

    def stage(count, edge, r_pair, fixed, r_fixed, what):
        """One stage, whole scenes where a whole proposal stands a chance, else entity by entity."""
        n_fixed = 0 if fixed is None else fixed.shape[-2]
        if 10 * candidates * _whole_scene_odds(sc, count, r_pair, n_fixed, r_fixed, edge) >= 1.0:
            def valid(x: torch.Tensor, envs: torch.Tensor) -> torch.Tensor:
                ok = (torch.ones(x.shape[:2], dtype=torch.bool, device=x.device) if fixed is None
                      else _min_cross_distance(x, fixed[envs, None]) > r_fixed)
                return ok & (_min_pairwise_distance(x) > r_pair) if r_pair is not None else ok
            return _draw(sc, n_envs, count, edge, valid, what, **kw)
        return _draw_entities(sc, n_envs, count, edge, r_pair, fixed, r_fixed, what, generator, device, dtype)

    obstacles = stage(sc.n_obstacles, sc.obstacle_radius, 2 * sc.obstacle_radius, None, 0.0, "obstacles")
    team = sc.team_safety_distance if sc.init == "safe" else None
    position = stage(sc.n_drones, sc.drone_radius, team, obstacles, sc.obstacle_safety_distance, "drones")
    target = stage(sc.n_drones, sc.drone_radius, sc.team_safety_distance, obstacles, sc.obstacle_safety_distance,
                   "targets")
    return {
        "position": position,
        "velocity": torch.zeros_like(position),
        "target": target,
        "obstacle_position": obstacles,
        "obstacle_radius": obstacle_radius,
    }
