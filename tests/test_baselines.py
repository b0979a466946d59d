"""GoToTargetController: the greedy reference policy reaches a free target and stays within bounds."""

import pytest
import torch
from tensordict.nn import TensorDictSequential

from safe_torchrl.baselines import GoToTargetController
from safe_torchrl.envs import DroneScenario
from safe_torchrl.evaluation import evaluate
from safe_torchrl.safety import HOCBFSafetyLayer


def test_alone_in_free_space_every_drone_arrives_and_stays():
    # One drone, no obstacles, anywhere in the world: within ζ for the last 10 steps of every
    # episode (the world diagonal at v_max fits well inside the episode; it settles, not overshoots).
    sc = DroneScenario(n_drones=1, n_obstacles=0)
    greedy = GoToTargetController.from_scenario(sc, out_key=("agents", "action"))
    m = evaluate(greedy, sc, episodes=64, seed=3, record=True)
    traj = m.pop("trajectories")
    assert m["success_rate"] == 1.0
    assert traj["reached"][:, -10:].all()


def test_actions_stay_in_the_box_and_vanish_at_rest_on_the_target():
    sc = DroneScenario()
    c = GoToTargetController.from_scenario(sc)
    g = torch.Generator().manual_seed(0)
    p = torch.rand(4096, 3, 2, generator=g) * 2
    v = (torch.rand(4096, 3, 2, generator=g) - 0.5) * 0.2
    t = torch.rand(4096, 3, 2, generator=g) * 2
    u = c.action(p, v, t)
    assert torch.isfinite(u).all() and float(u.abs().amax()) <= sc.u_max
    assert torch.equal(c.action(t, torch.zeros_like(v), t), torch.zeros_like(u))


def test_under_the_shield_the_greedy_policy_never_touches_anything():
    # The controller drives straight at obstacles and teammates; the HOCBF layer alone keeps
    # every drone out of contact (the shield's property, with a policy that does not help it).
    sc = DroneScenario(n_drones=4, n_obstacles=3)
    policy = TensorDictSequential(GoToTargetController.from_scenario(sc), HOCBFSafetyLayer.from_scenario(sc))
    m = evaluate(policy, sc, episodes=32, seed=5)
    assert m["collisions_per_drone"] == 0.0
    assert m["intervention_share"] > 0  # the shield did act


@pytest.mark.parametrize("kwargs, message", [
    (dict(u_max=0.0, v_max=0.1), "u_max"), (dict(u_max=0.02, v_max=0.1, braking=1.5), "braking"),
    (dict(u_max=0.02, v_max=0.1, tau=0.0), "tau"),
])
def test_bad_arguments_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        GoToTargetController(**kwargs)
