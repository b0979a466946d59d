"""The forward-invariance grid: scenes and adversarial nominal policies (tests and ``bench_invariance``).

Each policy is a TensorDict module writing ``("agents", "action")`` from the state keys, so it
drives a :class:`~safe_torchrl.envs.MultiDroneEnv` behind an
:class:`~safe_torchrl.safety.HOCBFSafetyTransform`: random actions at twice the box, and full
thrust (5× the box, clipped by the shield's box rows) at the nearest obstacle or at the swarm's
centre, which press every drone into its barriers at once.
"""

import torch
from tensordict.nn import TensorDictModule

from safe_torchrl.envs import DroneScenario

__all__ = ["POLICIES", "SCENES", "random_policy", "at_nearest_obstacle", "at_swarm_centre"]


def random_policy(sc, seed):
    g = torch.Generator().manual_seed(seed)

    def act(p):
        return (torch.rand(p.shape, generator=g) * 2 - 1) * sc.u_max * 2

    return TensorDictModule(act, in_keys=[("agents", "position")], out_keys=[("agents", "action")])


def at_nearest_obstacle(sc):
    def act(p, o):
        off = o.unsqueeze(-3) - p.unsqueeze(-2)  # [B, N, M, d]
        nearest = off.norm(dim=-1).argmin(-1, keepdim=True)
        d = off.gather(-2, nearest.unsqueeze(-1).expand(*nearest.shape, p.shape[-1])).squeeze(-2)
        return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-9) * sc.u_max * 5

    return TensorDictModule(act, in_keys=[("agents", "position"), ("obstacles", "position")], out_keys=[("agents", "action")])


def at_swarm_centre(sc):
    def act(p):
        d = p.mean(-2, keepdim=True) - p
        return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-9) * sc.u_max * 5

    return TensorDictModule(act, in_keys=[("agents", "position")], out_keys=[("agents", "action")])


POLICIES = {"random": lambda sc: random_policy(sc, 0), "nearest_obstacle": at_nearest_obstacle, "swarm_centre": at_swarm_centre}
# the shield reads the state keys only: the paper's observation spares computing routes nobody reads
SCENES = {
    "2d_n3_m2": DroneScenario(observation="paper"),
    "3d_n3_m2": DroneScenario(dim=3, observation="paper"),
    "2d_n8_m3": DroneScenario(n_drones=8, n_obstacles=3, observation="paper"),
    "3d_n8_m3": DroneScenario(n_drones=8, n_obstacles=3, dim=3, observation="paper"),
}

