"""A picklable env factory: what worker processes and Ray actors call to build their envs."""

from __future__ import annotations

from typing import Optional

from safe_torchrl.envs import DroneScenario, MultiDroneEnv

__all__ = ["make_env"]


def make_env(scenario: DroneScenario, num_envs: int, seed: Optional[int] = None, device: str = "cpu",
             shield: Optional[dict] = None):
    """A batched :class:`MultiDroneEnv`, shielded by an :class:`HOCBFSafetyTransform` when
    ``shield`` (the transform's ``from_scenario`` keywords) is given.

    Module-level, so ``functools.partial(make_env, ...)`` pickles to other processes and hosts.

    Examples:
        >>> env = make_env(DroneScenario(), num_envs=2, seed=0, shield={})
        >>> env.rollout(3)["next", "agents", "safe_action"].shape
        torch.Size([2, 3, 3, 2])
    """
    env = MultiDroneEnv(scenario, num_envs=num_envs, seed=seed, device=device)
    if shield is not None:
        from safe_torchrl.safety import HOCBFSafetyTransform

        env = env.append_transform(HOCBFSafetyTransform.from_scenario(scenario, **shield))
    return env

