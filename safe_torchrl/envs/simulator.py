"""The one batched simulator behind both the TorchRL env and the PettingZoo twin.

It owns the state tensors (positions, velocities, targets, obstacles, step counters) and the
random generator, and advances them with :mod:`safe_torchrl.envs.dynamics`. The wrappers only
translate its tensors into TensorDicts or PettingZoo dicts, so the two APIs cannot drift apart.
"""

from __future__ import annotations

from typing import Dict, Optional

import torch

from safe_torchrl.envs import dynamics
from safe_torchrl.envs.observation import encode_observation
from safe_torchrl.envs.sampling import sample_scene
from safe_torchrl.envs.scenario import DroneScenario

__all__ = ["DroneSimulator"]


class DroneSimulator:
    """Batched state and physics of ``num_envs`` independent scenes.

    Attributes (all [num_envs, ...]): ``position``, ``velocity``, ``target`` [B, N, d];
    ``obstacle_position`` [B, M, d]; ``obstacle_radius`` [B, M]; ``step_count`` [B].
    """

    def __init__(
        self,
        scenario: DroneScenario,
        num_envs: int,
        device: torch.device | str = "cpu",
        seed: Optional[int] = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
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
        reward, at_target = dynamics.reward(sc, geo["target_distance"][..., 0], team, obstacle)
        observation = encode_observation(
            self.position, self.velocity, self.target, self.obstacle_position,
            sc.world_size, sc.v_max, sc.observation, geo=geo, target_tolerance=sc.target_tolerance,
            route_radius=sc.route_radius, route_team_radius=sc.route_team_radius,
        )
        return {
            "reward": reward,
            "collision_team": team,
            "collision_obstacle": obstacle,
            "reached": at_target,
            "observation": observation,
        }
