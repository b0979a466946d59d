"""Batched rejection sampling of initial scenes (paper §5.1: SI and UI initialisation).

Obstacles, then drones, then targets are drawn in three stages; each stage draws ``candidates``
proposals per environment at once and keeps the first one that satisfies every distance rule,
so the loop runs over sampling rounds, never over environments or agents. A stage that finds no
valid proposal within ``scenario.max_sampling_rounds`` rounds raises, so an impossible scene
fails loudly instead of hanging.
"""

from __future__ import annotations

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

    obstacles = _draw(
        sc, n_envs, sc.n_obstacles, sc.obstacle_radius,
        lambda o, envs: _min_pairwise_distance(o) > 2 * sc.obstacle_radius,
        "obstacles", **kw,
    )

    def clear_of_obstacles(x: torch.Tensor, envs: torch.Tensor) -> torch.Tensor:
        return _min_cross_distance(x, obstacles[envs, None]) > sc.obstacle_safety_distance

    def apart_and_clear(x: torch.Tensor, envs: torch.Tensor) -> torch.Tensor:
        return clear_of_obstacles(x, envs) & (_min_pairwise_distance(x) > sc.team_safety_distance)

    drone_ok = apart_and_clear if sc.init == "safe" else clear_of_obstacles
    position = _draw(sc, n_envs, sc.n_drones, sc.drone_radius, drone_ok, "drones", **kw)
    target = _draw(
        sc, n_envs, sc.n_drones, sc.drone_radius,
        apart_and_clear, "targets", **kw,
    )
    return {
        "position": position,
        "velocity": torch.zeros_like(position),
        "target": target,
        "obstacle_position": obstacles,
        "obstacle_radius": obstacle_radius,
    }
