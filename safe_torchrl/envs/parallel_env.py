"""MultiDroneParallelEnv: the same scene as a PettingZoo ParallelEnv (one scene, numpy I/O).

It runs on :class:`DroneSimulator` with ``num_envs=1`` — the physics, sampling and observation
of :class:`MultiDroneEnv` — so for the same seed and actions both produce the same trajectory.
"""

from __future__ import annotations

import functools
from typing import Dict, Optional

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from safe_torchrl.envs.scenario import DroneScenario
from safe_torchrl.envs.simulator import DroneSimulator

__all__ = ["MultiDroneParallelEnv"]


class MultiDroneParallelEnv(ParallelEnv):
    """PettingZoo twin of :class:`~safe_torchrl.envs.MultiDroneEnv`.

    Agents are ``"drone_0" … "drone_{N-1}"``; observations are float32 vectors of
    ``scenario.observation_size``; actions are accelerations in ``Box(-u_max, u_max, (d,))``.
    ``infos[agent]`` holds the contact and reached flags. Episodes truncate at ``max_steps``.

    Examples:
        >>> import numpy as np
        >>> from safe_torchrl.envs import MultiDroneParallelEnv
        >>> env = MultiDroneParallelEnv(seed=0)
        >>> obs, infos = env.reset()
        >>> obs, rew, term, trunc, infos = env.step({a: np.zeros(2, np.float32) for a in env.agents})
        >>> sorted(rew)
        ['drone_0', 'drone_1', 'drone_2']
    """

    metadata = {"render_modes": ["rgb_array"], "name": "multi_drone_v0", "render_fps": 10, "is_parallelizable": True}

    def __init__(
        self,
        scenario: Optional[DroneScenario] = None,
        seed: Optional[int] = None,
        render_mode: Optional[str] = None,
    ) -> None:
        self.scenario = DroneScenario() if scenario is None else scenario
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.possible_agents = [f"drone_{i}" for i in range(self.scenario.n_drones)]
        self.agents: list = []
        self.sim = DroneSimulator(self.scenario, 1, seed=seed)
        self._trail: list = []

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-np.inf, np.inf, shape=(self.scenario.observation_size,), dtype=np.float32)

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Box:
        u = self.scenario.u_max
        return spaces.Box(-u, u, shape=(self.scenario.dim,), dtype=np.float32)

    def _per_agent(self, x: torch.Tensor) -> Dict[str, np.ndarray]:
        arr = x[0].detach().cpu().numpy()
        return {a: arr[i] for i, a in enumerate(self.possible_agents)}

    def _infos(self, out: dict) -> Dict[str, dict]:
        keys = ("collision_team", "collision_obstacle", "reached")
        flags = {k: out[k][0].cpu().numpy() for k in keys}
        return {a: {k: bool(flags[k][i]) for k in keys} for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None):
        if seed is not None:
            self.sim.seed(seed)
        self.sim.reset()
        self.agents = list(self.possible_agents)
        self._trail = [self.sim.position[0].cpu().numpy().copy()]
        out = self.sim.evaluate()
        return self._per_agent(out["observation"]), self._infos(out)

    def step(self, actions: Dict[str, np.ndarray]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self.possible_agents]
        if missing or unknown:
            raise ValueError(f"actions must hold one entry per live agent; missing {missing}, unknown {unknown}")
        d = self.scenario.dim
        rows = []
        for a in self.possible_agents:
            u = np.asarray(actions[a], dtype=np.float32)
            if u.shape != (d,):
                raise ValueError(f"action of {a} must have shape ({d},), got {u.shape}")
            rows.append(u)
        action = torch.as_tensor(np.stack(rows))[None]
        out = self.sim.step(action)  # validates NaN/inf before touching the state
        self._trail.append(self.sim.position[0].cpu().numpy().copy())
        truncated = bool(out["truncated"][0])
        obs = self._per_agent(out["observation"])
        rewards = {a: float(r) for a, r in self._per_agent(out["reward"]).items()}
        terminations = {a: False for a in self.agents}
        truncations = {a: truncated for a in self.agents}
        infos = self._infos(out)
        if truncated:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Global state: every drone's observation, concatenated (paper eq. 25)."""
        return self.sim.evaluate()["observation"][0].reshape(-1).cpu().numpy()

    def render(self) -> Optional[np.ndarray]:
        if self.render_mode is None:
            return None
        from safe_torchrl.envs.render import render_scene

        sim, sc = self.sim, self.scenario
        return render_scene(
            np.stack(self._trail),
            sim.target[0].cpu().numpy(),
            sim.obstacle_position[0].cpu().numpy(),
            sim.obstacle_radius[0].cpu().numpy(),
            sc.drone_radius,
            sc.world_size,
            safety_margin=sc.barrier_margin,
            title=f"step {int(sim.step_count[0])}",
            buildings=None if sim.buildings is None else torch.stack(sim.buildings, 1).cpu().numpy(),
        )

    def close(self) -> None:
        self._trail = []
