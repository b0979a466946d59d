"""Forward invariance measured in the simulator as written (discrete time, real bounds).

From safe starts, shielded random and adversarial nominal actions must never bring two bodies
into contact; the share of agent-steps where the QP needed slack is printed (``pytest -s``).
From unsafe starts, violated barriers must recover to h ≥ 0.
"""

import pytest
import torch

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.envs.dynamics import geometry
from safe_torchrl.safety import HOCBFSafetyTransform
from safe_torchrl.testing.invariance import POLICIES, SCENES, random_policy


# without the deadlock escape, and with it (the default; tests/safety/test_escape.py) for the
# policies that press into barriers, where it acts: it changes only the action the QP projects
ESCAPES = {"none": dict(escape_distance=None), "disc": dict(escape_distance=0.1)}
CASES = [(policy, "none") for policy in POLICIES] + [("nearest_obstacle", "disc"), ("swarm_centre", "disc")]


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
