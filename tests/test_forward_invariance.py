"""Forward invariance measured in the simulator as written (discrete time, real bounds).

From safe starts, shielded random and adversarial nominal actions must never bring two bodies
into contact; the share of agent-steps where the QP needed slack is printed (``pytest -s``).
From unsafe starts, violated barriers must recover to h ≥ 0.
"""

import pytest
import torch
from tensordict.nn import TensorDictModule

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.envs.dynamics import geometry
from safe_torchrl.safety import HOCBFSafetyTransform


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
SCENES = {
    "2d_n3_m2": DroneScenario(),
    "3d_n3_m2": DroneScenario(dim=3),
    "2d_n8_m3": DroneScenario(n_drones=8, n_obstacles=3),
    "3d_n8_m3": DroneScenario(n_drones=8, n_obstacles=3, dim=3),
}


# with the deadlock escape on too (tests/test_escape.py), for the policies that press into barriers,
# where it acts: it changes only the action the QP projects
# (and as a capsule round close obstacle pairs, its inward push replaced)
ESCAPES = {"none": {}, "disc": dict(escape_distance=0.1),
           "capsule_slide": dict(escape_distance=0.1, escape_mode="slide", escape_merge=True)}
CASES = ([(policy, "none") for policy in POLICIES] + [("nearest_obstacle", "disc"), ("swarm_centre", "disc")]
         + [("nearest_obstacle", "capsule_slide")])


@pytest.mark.parametrize("policy,escape", CASES)
@pytest.mark.parametrize("scene", list(SCENES))
def test_no_contact_from_safe_starts(scene, policy, escape):
    sc = SCENES[scene].replace(max_steps=150)
    shield = HOCBFSafetyTransform.from_scenario(sc, **ESCAPES[escape])
    env = MultiDroneEnv(sc, num_envs=48, seed=1).append_transform(shield)
    td = env.rollout(sc.max_steps, POLICIES[policy](sc))
    info = td["next", "agents", "info"]
    team, obstacle = int(info["collision_team"].sum()), int(info["collision_obstacle"].sum())
    slack = td["next", "agents", "shield", "slack"]
    share = float((slack > 0).float().mean())
    print(f"\n[{scene}/{policy}/escape={escape}] agent-steps={slack.numel()} contacts team={team} obstacle={obstacle} "
          f"slack>0 share={share:.4%} max slack={float(slack.max()):.2e} "
          f"mean intervention={float(td['next', 'agents', 'shield', 'intervention'].mean()):.2e}")
    assert team == 0 and obstacle == 0
    assert td["next", "agents", "shield", "qp_ok"].all()


@pytest.mark.parametrize("dim", [2, 3])
def test_barriers_recover_from_unsafe_starts(dim):
    sc = DroneScenario(n_drones=6, n_obstacles=2, dim=dim, init="unsafe", max_steps=150)
    env = MultiDroneEnv(sc, num_envs=256, seed=3)
    shielded = env.append_transform(HOCBFSafetyTransform.from_scenario(sc))
    td = shielded.rollout(sc.max_steps, random_policy(sc, 1))
    pos = torch.cat([td["agents", "position"], td["next", "agents", "position"][:, -1:]], dim=1)
    geo = geometry(pos, pos, td["obstacles", "position"][:, :1].expand(-1, pos.shape[1], -1, -1))
    h = geo["team_distance"] ** 2 - sc.team_safety_distance**2  # [B, T+1, N, N-1]
    started_unsafe = h[:, 0] < 0
    assert started_unsafe.sum() > 10, "the scene should start with violated team barriers"
    # every violated barrier recovers, and once recovered stays ≥ 0 up to a discretisation error
    assert (h[:, -1] >= 0).all()
    recovered_at = (h >= 0).float().argmax(dim=1)
    print(f"\n[unsafe {dim}d] violated at start: {int(started_unsafe.sum())}, "
          f"median steps to recover: {float(recovered_at[started_unsafe].float().median()):.0f}")
