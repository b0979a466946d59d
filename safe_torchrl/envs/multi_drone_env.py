"""MultiDroneEnv: the paper's scene as a batched TorchRL environment."""

from __future__ import annotations

from typing import Optional

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from safe_torchrl.envs.scenario import DroneScenario
from safe_torchrl.envs.simulator import DroneSimulator

__all__ = ["MultiDroneEnv"]


class MultiDroneEnv(EnvBase):
    """N double-integrator drones flying to their targets among obstacles, ``num_envs`` at once.

    All math is batched over environments and drones (one :class:`DroneSimulator`); episodes
    never terminate on collision and truncate at ``scenario.max_steps`` (paper §5.1).

    Keys (group ``"agents"`` with per-agent batch dim, ``B = [num_envs]``):

    * observation: ``("agents", "observation")`` [B, N, obs] (see
      :mod:`safe_torchrl.envs.observation`), the physical state the safety layer needs
      ``("agents", "position"|"velocity"|"target")`` [B, N, d],
      ``("obstacles", "position")`` [B, M, d], ``("obstacles", "radius")`` [B, M], and the flags
      ``("agents", "info", "collision_team"|"collision_obstacle"|"reached")`` [B, N, 1] (bool);
    * action: ``("agents", "action")`` [B, N, d], accelerations in [−u_max, u_max] (larger
      values saturate; NaN/inf or a wrong shape raise before the state changes);
    * reward: ``("agents", "reward")`` [B, N, 1] (eq. 26–31);
    * done: ``("agents", "done"|"terminated"|"truncated")`` [B, N, 1] and root
      ``"done"|"terminated"|"truncated"`` [B, 1].

    Args:
        scenario: the scene (default :class:`DroneScenario()`).
        num_envs: batch size.
        seed: seed of the scene generator (random when None).
        device: torch device of every tensor.
        memory_limit_bytes: bound on the memory a reset may need (None: ``$SAFE_TORCHRL_MAX_BYTES``,
            else 8 GiB; ``math.inf``: none). The all-pairs observation makes that grow as B·N² (B·N³
            for the route layout), so a scene over the bound is refused with
            :class:`~safe_torchrl.envs.simulator.SceneTooLargeError` before anything is allocated,
            naming the estimate (:func:`~safe_torchrl.envs.simulator.estimate_reset_bytes`, an upper
            estimate of the peak memory of construction and reset) and the bound.

    Examples:
        >>> from safe_torchrl.envs import DroneScenario, MultiDroneEnv
        >>> env = MultiDroneEnv(DroneScenario(n_drones=3), num_envs=4, seed=0)
        >>> td = env.rollout(10)
        >>> td["next", "agents", "reward"].shape
        torch.Size([4, 10, 3, 1])
        >>> MultiDroneEnv(DroneScenario(n_drones=20000, n_obstacles=0, world_size=1e4))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        safe_torchrl.envs.simulator.SceneTooLargeError: 1 scene(s) of 20000 drones and 0 obstacles ...
    """

    def __init__(
        self,
        scenario: Optional[DroneScenario] = None,
        num_envs: int = 1,
        seed: Optional[int] = None,
        device: torch.device | str = "cpu",
        memory_limit_bytes: "float | None" = None,
    ) -> None:
        scenario = DroneScenario() if scenario is None else scenario
        if not isinstance(scenario, DroneScenario):
            raise TypeError(f"scenario must be a DroneScenario, got {type(scenario).__name__}")
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.scenario = scenario
        self.num_envs = num_envs
        self.sim = DroneSimulator(scenario, num_envs, device=self.device, seed=seed,
                                  memory_limit_bytes=memory_limit_bytes)
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        sc, b, dev = self.scenario, self.num_envs, self.device
        n, m, d = sc.n_drones, sc.n_obstacles, sc.dim
        flag = lambda: Categorical(2, shape=(b, n, 1), dtype=torch.bool, device=dev)  # noqa: E731
        self.observation_spec = Composite(
            agents=Composite(
                observation=Unbounded((b, n, sc.observation_size), device=dev),
                position=Unbounded((b, n, d), device=dev),
                velocity=Bounded(-sc.v_max, sc.v_max, (b, n, d), device=dev),
                target=Unbounded((b, n, d), device=dev),
                info=Composite(
                    collision_team=flag(), collision_obstacle=flag(), reached=flag(), shape=(b, n), device=dev
                ),
                shape=(b, n),
                device=dev,
            ),
            obstacles=Composite(
                position=Unbounded((b, m, d), device=dev),
                radius=Unbounded((b, m), device=dev),
                shape=(b, m),
                device=dev,
            ),
            shape=(b,),
            device=dev,
        )
        self.action_spec = Composite(
            agents=Composite(
                action=Bounded(-sc.u_max, sc.u_max, (b, n, d), device=dev), shape=(b, n), device=dev
            ),
            shape=(b,),
            device=dev,
        )
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded((b, n, 1), device=dev), shape=(b, n), device=dev),
            shape=(b,),
            device=dev,
        )
        done = lambda *s: Categorical(2, shape=s, dtype=torch.bool, device=dev)  # noqa: E731
        self.done_spec = Composite(
            done=done(b, 1),
            terminated=done(b, 1),
            truncated=done(b, 1),
            agents=Composite(
                done=done(b, n, 1), terminated=done(b, n, 1), truncated=done(b, n, 1), shape=(b, n), device=dev
            ),
            shape=(b,),
            device=dev,
        )

    # ------------------------------------------------------------------ core
    def _set_seed(self, seed: Optional[int]) -> None:
        self.sim.seed(seed)

    def _pack(self, flags: dict, truncated: torch.Tensor, reward: Optional[torch.Tensor]) -> TensorDictBase:
        """The simulator's state and flags as the TensorDict of the specs (see the class docstring)."""
        sim, n, b, dev = self.sim, self.scenario.n_drones, self.batch_size, self.device
        done = truncated.unsqueeze(-1)  # [B, 1]; episodes only truncate
        never = torch.zeros_like(done)
        per_agent = lambda x: x.unsqueeze(-2).expand(-1, n, 1)  # noqa: E731
        agents = {
            "observation": flags["observation"],
            "position": sim.position,
            "velocity": sim.velocity,
            "target": sim.target,
            "info": TensorDict({k: flags[k].unsqueeze(-1) for k in ("collision_team", "collision_obstacle", "reached")},
                               batch_size=(*b, n), device=dev),
            "done": per_agent(done),
            "terminated": per_agent(never),
            "truncated": per_agent(done),
        }
        if reward is not None:
            agents["reward"] = reward.unsqueeze(-1)
        return TensorDict(
            {
                "agents": TensorDict(agents, batch_size=(*b, n), device=dev),
                "obstacles": TensorDict({"position": sim.obstacle_position, "radius": sim.obstacle_radius},
                                        batch_size=(*b, self.scenario.n_obstacles), device=dev),
                "done": done,
                "terminated": never,
                "truncated": done,
            },
            batch_size=b,
            device=dev,
        )

    def _reset(self, tensordict: Optional[TensorDictBase] = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None:
            root = tensordict.get("_reset", None)
            agents = tensordict.get(("agents", "_reset"), None)
            if root is not None:
                mask = root.reshape(self.num_envs, -1).any(-1)
            if agents is not None:
                agents = agents.reshape(self.num_envs, -1).any(-1)
                mask = agents if mask is None else mask | agents
        self.sim.reset(mask)
        return self._pack(self.sim.evaluate(), self.sim.step_count >= self.scenario.max_steps, None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.sim.step(tensordict.get(("agents", "action")))
        return self._pack(out, out["truncated"], out["reward"])

    def __repr__(self) -> str:
        sc = self.scenario
        return (
            f"MultiDroneEnv(num_envs={self.num_envs}, n_drones={sc.n_drones}, n_obstacles={sc.n_obstacles}, "
            f"dim={sc.dim}, init={sc.init!r}, device={self.device})"
        )
