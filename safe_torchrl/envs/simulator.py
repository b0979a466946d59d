"""The one batched simulator behind both the TorchRL env and the PettingZoo twin.

It owns the state tensors (positions, velocities, targets, obstacles, step counters) and the
random generator, and advances them with :mod:`safe_torchrl.envs.dynamics`. The wrappers only
translate its tensors into TensorDicts or PettingZoo dicts, so the two APIs cannot drift apart.
"""

from __future__ import annotations

import math
import os
from typing import Dict, Optional

import torch

from safe_torchrl.envs import dynamics
from safe_torchrl.envs.buildings import box_offset
from safe_torchrl.envs.observation import encode_observation
from safe_torchrl.envs.disc_graph import GRAPH_SIDES
from safe_torchrl.envs.route import GRAPH_DISCS, ROUTE_DISCS
from safe_torchrl.envs.sampling import sample_scene, sampling_bytes
from safe_torchrl.envs.scenario import DroneScenario

__all__ = ["DroneSimulator", "SceneTooLargeError", "estimate_reset_bytes", "check_reset_memory", "memory_limit"]

#: Default bound on :func:`estimate_reset_bytes` (8 GiB), below the 24 GB of the machines we run on.
DEFAULT_MEMORY_LIMIT = 8 * 2**30
MEMORY_LIMIT_VARIABLE = "SAFE_TORCHRL_MAX_BYTES"


class SceneTooLargeError(ValueError):
    """A scene (with its batch size) whose reset would need more memory than the bound."""


def estimate_reset_bytes(scenario: DroneScenario, num_envs: int) -> int:
    """Upper-ish estimate, in bytes, of the peak memory that building a :class:`MultiDroneEnv` of
    ``num_envs`` scenes and resetting it takes (float32; a step takes no more).

    Every drone sees every other drone and target, so the N² terms dominate: the observation
    [B, N, obs] (obs ≈ (3d+1)N in the route layout, 2dN in the paper's), of which the env's spec keeps
    two more (its bounds), and :func:`~safe_torchrl.envs.dynamics.geometry`'s offsets and distances
    [d, B, N, N + M] with the observation's parts; the route layout adds its overlap and arc matrices
    [B, N, k, k] over each drone's k = min(N − 1 + M, ``route.ROUTE_DISCS``) nearest discs, and sampling adds
    :func:`sampling_bytes`. The coefficients are fitted to the peak RSS growth of construction and
    reset over N = 3…1024, M = 0…160, B = 1…4096, both layouts, d = 2 and 3, crowded and sparse,
    and rounded up so that the estimate stays above the measured peak (the arc matrices are sized
    for a drone whose blocking cluster takes in every disc, so sparse route scenes are
    over-estimated most); docs/security.md gives the fit. Below 32 MiB the 16 MiB floor dominates.
    """
    sc, b = scenario, num_envs
    n, m, d = sc.n_drones, sc.n_obstacles, sc.dim
    observation = 4 * b * n * sc.observation_size
    evaluate = (40 * d + 8) * b * n * (n + m) + 8 * n * n  # geometry and the observation's parts; the cached roll index
    if sc.observation == "route":
        k = n - 1 + m
        near = min(k, ROUTE_DISCS)  # the route's overlap and arc matrices are over each drone's nearest discs
        evaluate += 48 * b * n * near * near + 64 * d * b * n * k  # those matrices; per-disc offsets and distances
        if sc.planner == "graph":  # the graph's leg matrices [B·N, M, M] over M = 2 + 8·K nodes (disc_graph)
            nodes = 2 + GRAPH_SIDES * min(k, GRAPH_DISCS)
            evaluate += 64 * b * n * nodes * nodes
    # the observation spec's bounds are two observations, four while they are built, and the heap
    # they leave behind is not all reused by the reset that follows
    return 16 * 2**20 + 4 * observation + max(sampling_bytes(sc, b), evaluate)


def memory_limit(limit: "float | None" = None) -> float:
    """The bound on :func:`estimate_reset_bytes`: ``limit`` if given, else ``$SAFE_TORCHRL_MAX_BYTES``,
    else :data:`DEFAULT_MEMORY_LIMIT` (8 GiB); ``math.inf`` lifts it."""
    source = "memory_limit_bytes"
    if limit is None and os.environ.get(MEMORY_LIMIT_VARIABLE, "").strip():
        source, limit = MEMORY_LIMIT_VARIABLE, os.environ[MEMORY_LIMIT_VARIABLE]
        try:
            limit = float(limit)
        except ValueError:
            raise ValueError(f"{MEMORY_LIMIT_VARIABLE} must be a number of bytes, got {limit!r}") from None
    if limit is None:
        return DEFAULT_MEMORY_LIMIT
    if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not limit > 0:
        raise ValueError(f"{source} must be a number of bytes > 0 (math.inf: no bound), got {limit!r}")
    return limit


def _size(n: float) -> str:
    unit = min(max(1, int(math.log(max(n, 1), 1024))), 4)
    return f"{n / 1024**unit:.3g} {('KiB', 'MiB', 'GiB', 'TiB')[unit - 1]}"


def check_reset_memory(scenario: DroneScenario, num_envs: int, limit: "float | None" = None) -> int:
    """Raise :class:`SceneTooLargeError` when ``estimate_reset_bytes`` exceeds :func:`memory_limit`
    (before anything is allocated); returns the estimate."""
    need, bound = estimate_reset_bytes(scenario, num_envs), memory_limit(limit)
    if need > bound:
        sc = scenario
        raise SceneTooLargeError(
            f"{num_envs} scene(s) of {sc.n_drones} drones and {sc.n_obstacles} obstacles (dim={sc.dim}, "
            f"observation={sc.observation!r}) would need about {_size(need)} ({need:.3g} bytes) to reset, over the "
            f"bound of {_size(bound)} ({bound:.3g} bytes); lower n_drones, n_obstacles or num_envs"
            + (", or use observation='paper' (no route term)" if sc.observation == "route" else "")
            + f", or raise the bound (memory_limit_bytes= or ${MEMORY_LIMIT_VARIABLE})"
        )
    return need


class DroneSimulator:
    """Batched state and physics of ``num_envs`` independent scenes.

    Attributes (all [num_envs, ...]): ``position``, ``velocity``, ``target`` [B, N, d];
    ``obstacle_position`` [B, M, d]; ``obstacle_radius`` [B, M]; ``step_count`` [B]; and the scene's fixed
    ``buildings`` (low, high) [K, d] (None without).

    A scene whose :func:`estimate_reset_bytes` with this ``num_envs`` exceeds ``memory_limit_bytes``
    (None: ``$SAFE_TORCHRL_MAX_BYTES``, else 8 GiB; ``math.inf``: no bound) is refused with
    :class:`SceneTooLargeError` before anything is allocated, instead of growing until the system
    kills the process (the estimate counts the env's specs too, so it is higher for the simulator alone).
    """

    def __init__(
        self,
        scenario: DroneScenario,
        num_envs: int,
        device: torch.device | str = "cpu",
        seed: Optional[int] = None,
        dtype: torch.dtype = torch.float32,
        memory_limit_bytes: "float | None" = None,
    ) -> None:
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        check_reset_memory(scenario, num_envs, memory_limit_bytes)
        self.scenario, self.num_envs = scenario, num_envs
        self.device, self.dtype = torch.device(device), dtype
        self.generator = torch.Generator(device=self.device)
        self.seed(seed)
        sc, b = scenario, num_envs
        shape = (b, sc.n_drones, sc.dim)
        self.position = torch.zeros(shape, device=self.device, dtype=dtype)
        self.velocity = torch.zeros(shape, device=self.device, dtype=dtype)
        self.target = torch.zeros(shape, device=self.device, dtype=dtype)
        self.obstacle_position = torch.zeros(b, sc.n_obstacles, sc.dim, device=self.device, dtype=dtype)
        self.obstacle_radius = torch.zeros(b, sc.n_obstacles, device=self.device, dtype=dtype)
        self.step_count = torch.zeros(b, dtype=torch.long, device=self.device)
        #: the buildings' (low, high) [K, d] (None without)
        self.buildings = sc.building_bounds(dtype, self.device) if sc.buildings else None

    def seed(self, seed: Optional[int]) -> int:
        if seed is None:
            seed = int(torch.randint(0, 2**62, (1,)).item())
        self.generator.manual_seed(int(seed))
        return int(seed)

    def reset(self, mask: Optional[torch.Tensor] = None) -> None:
        """Draw new scenes for the environments where ``mask`` [B] is True (all when None)."""
        if mask is None:
            idx = torch.arange(self.num_envs, device=self.device)
        else:
            idx = mask.nonzero().squeeze(-1)
        n = idx.numel()
        if n == 0:
            return
        scene = sample_scene(self.scenario, n, self.generator, self.device, self.dtype)
        # Out of place: the TensorDicts handed out earlier (rollouts, collector buffers, replay
        # data) hold these very tensors; writing the new scene into them would rewrite the past
        # episode's obstacles, targets and last state with the next episode's.
        self.position = self.position.index_copy(0, idx, scene["position"])
        self.velocity = self.velocity.index_copy(0, idx, scene["velocity"])
        self.target = self.target.index_copy(0, idx, scene["target"])
        self.obstacle_position = self.obstacle_position.index_copy(0, idx, scene["obstacle_position"])
        self.obstacle_radius = self.obstacle_radius.index_copy(0, idx, scene["obstacle_radius"])
        self.step_count = self.step_count.index_copy(0, idx, torch.zeros_like(idx))

    def check_action(self, action: torch.Tensor) -> None:
        """Raise ValueError for an action of the wrong shape or with NaN/inf (state untouched)."""
        expected = (self.num_envs, self.scenario.n_drones, self.scenario.dim)
        if not isinstance(action, torch.Tensor):
            raise ValueError(f"action must be a torch.Tensor of shape {expected}, got {type(action).__name__}")
        if tuple(action.shape) != expected:
            raise ValueError(
                f"action must have shape {expected} (num_envs, n_drones, dim), got {tuple(action.shape)}"
            )
        if not bool(torch.isfinite(action).all()):
            bad = (~torch.isfinite(action)).any(-1).nonzero()[:5].tolist()
            raise ValueError(f"action contains NaN or inf (first [env, drone] entries: {bad}); state left unchanged")

    def step(self, action: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Advance every env by one period. ``action`` [B, N, d] is saturated at ±u_max.

        Returns per-drone ``reward``, ``collision_team``, ``collision_obstacle``, ``reached``
        [B, N] and per-env ``truncated`` [B].
        """
        self.check_action(action)
        sc = self.scenario
        u = action.to(self.dtype).clamp(-sc.u_max, sc.u_max)
        self.position, self.velocity = dynamics.integrate(self.position, self.velocity, u, sc.dt, sc.v_max)
        self.step_count = self.step_count + 1
        out = self.evaluate()
        out["truncated"] = self.step_count >= sc.max_steps
        return out

    def evaluate(self) -> Dict[str, torch.Tensor]:
        """Reward, flags and observation of the current state (reward is meaningful after a step)."""
        sc = self.scenario
        geo = dynamics.geometry(self.position, self.target, self.obstacle_position)
        team, obstacle = dynamics.contacts(geo, self.obstacle_radius, sc.drone_radius)
        if self.buildings is not None:  # touching a building is an obstacle contact; the observation reads the same offsets
            geo["building_offset"] = box_offset(self.position, *self.buildings)
            obstacle = obstacle | (geo["building_offset"].norm(dim=-1) < sc.drone_radius).any(-1)
        reward, at_target = dynamics.reward(sc, geo["target_distance"][..., 0], team, obstacle)
        observation = encode_observation(
            self.position, self.velocity, self.target, self.obstacle_position,
            sc.world_size, sc.v_max, sc.observation, geo=geo, target_tolerance=sc.target_tolerance,
            route_radius=sc.route_radius, route_team_radius=sc.route_team_radius,
            buildings=self.buildings, route_graph=sc.route_graph, observed_neighbours=sc.observed_neighbours,
            route_planner=sc.planner,
        )
        return {
            "reward": reward,
            "collision_team": team,
            "collision_obstacle": obstacle,
            "reached": at_target,
            "observation": observation,
        }
