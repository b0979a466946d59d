"""The shield on a second simulator: VMAS through TorchRL's VmasEnv.

From safe starts, shielded uniformly random and adversarial actions must never bring two bodies
into contact (centre distance < sum of radii, computed from the VMAS state after every step);
the same runs without the shield must have contacts, so the check can fail. The share of
agent-steps with slack is printed (``pytest -s``).
"""

import pytest

pytest.importorskip("vmas", reason="vmas is an optional extra (pip install 'safe_torchrl[vmas]'); the VMAS adapter cannot be tested without it")

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.libs.vmas import VmasEnv
from torchrl.envs.utils import check_env_specs

from safe_torchrl.integrations.vmas import (
    DEFAULT_MARGIN,
    ObstacleNavigationScenario,
    VmasShield,
    VmasState,
    clearance,
    toward_centre_policy,
    toward_nearest_policy,
    uniform_policy,
    world_state,
)

POLICIES = {"random": uniform_policy, "nearest": toward_nearest_policy, "centre": toward_centre_policy}


pytestmark = pytest.mark.usefixtures("one_thread")


def obstacle_env(transform, num_envs=32, seed=0, **scenario_kwargs):
    scenario_kwargs.setdefault("n_agents", 4)
    scenario_kwargs.setdefault("n_obstacles", 4)
    max_steps = scenario_kwargs.pop("max_steps", None)
    base = VmasEnv(ObstacleNavigationScenario(), num_envs=num_envs, seed=seed, max_steps=max_steps, **scenario_kwargs)
    return TransformedEnv(base, transform)


def rollout(env, policy_name, steps, seed=0):
    policy = uniform_policy(env, seed=seed) if policy_name == "random" else POLICIES[policy_name](env)
    with torch.no_grad():
        return env.rollout(steps, policy=policy, break_when_any_done=False)


def test_state_keys_follow_the_world_and_specs_hold():
    env = obstacle_env(VmasState(), num_envs=4)
    check_env_specs(env)
    td = env.reset()
    s = world_state(env.transform.world)
    torch.testing.assert_close(td["agents", "position"], s["position"])
    torch.testing.assert_close(td["obstacles", "position"], s["obstacle_position"])
    assert td["obstacles", "radius"].shape == (4, 4) and bool((td["obstacles", "radius"] == 0.15).all())
    assert td["agents", "position"].shape == (4, 4, 2) and td["agents", "contact"].dtype == torch.bool
    td = env.rand_step(td)
    torch.testing.assert_close(td["next", "agents", "velocity"], world_state(env.transform.world)["velocity"])
    check_env_specs(obstacle_env(VmasShield(), num_envs=4))


@pytest.mark.parametrize("policy", ["random", "nearest", "centre"])
def test_shield_keeps_zero_contacts_from_safe_starts(policy):
    steps, shielded = 300, obstacle_env(VmasShield(), max_steps=150)  # one reset halfway through
    start = clearance(shielded.transform.world)
    assert bool((start >= DEFAULT_MARGIN).all()), "the scenario must start safe"
    td = rollout(shielded, policy, steps)
    contact = td["next", "agents", "contact"]
    diag = td["next", "agents", "shield"]
    assert contact.shape == (32, steps, 4, 1)
    assert bool(td["next", "done"].any()), "the run should cross a reset"
    slack_share = float((diag["slack"] > 0).float().mean())
    print(f"\n{policy}: shielded contact-steps {int(contact.sum())}, slack share {slack_share:.2%}, "
          f"intervention share {float((diag['intervention'] > 1e-6).float().mean()):.1%}, "
          f"min clearance {float(td['next', 'agents', 'clearance'].min()):.4f}")
    assert int(contact.sum()) == 0
    assert bool(diag["qp_ok"].all())
    # VMAS executed an action inside its box; the policy's own action is kept
    assert bool((td["next", "agents", "safe_action"].abs() <= 1.0).all())
    if policy != "random":
        assert not torch.equal(td["agents", "action"], td["next", "agents", "safe_action"])

    bare = rollout(obstacle_env(VmasState(), max_steps=150), policy, steps)
    print(f"{policy}: unshielded contact-steps {int(bare['next', 'agents', 'contact'].sum())}")
    assert int(bare["next", "agents", "contact"].sum()) > 0, "without the shield the same run must have contacts"


def test_vmas_navigation_scenario_is_shielded_too():
    make = lambda t: TransformedEnv(VmasEnv("navigation", num_envs=32, seed=1, n_agents=4), t)  # noqa: E731
    td = rollout(make(VmasShield()), "nearest", 200)
    assert td["next", "obstacles", "position"].shape == (32, 200, 0, 2)
    assert int(td["next", "agents", "contact"].sum()) == 0
    assert int(rollout(make(VmasState()), "nearest", 200)["next", "agents", "contact"].sum()) > 0


def test_force_mass_mapping_and_its_box():
    # a = x·μ/m: with m = 2, μ = 0.5, u_range = 2 the shield's box is |a| ≤ 0.5 m/s²
    env = obstacle_env(VmasShield(), num_envs=16, seed=3, mass=2.0, u_multiplier=0.5, u_range=2.0, substeps=2)
    layer = env.transform.layer
    assert layer.row_kwargs["u_max"] == pytest.approx(0.5)
    assert layer.row_kwargs["v_max"] == pytest.approx(1.25 * 0.5 * 2**0.5 * 0.1 / 0.25)
    td = rollout(env, "random", 150)
    nominal, safe = td["agents", "action"], td["next", "agents", "safe_action"]
    diag = td["next", "agents", "shield"]
    untouched = diag["intervention"].squeeze(-1) <= 1e-6
    assert bool(untouched.any()) and bool((~untouched).any())
    torch.testing.assert_close(safe[untouched], nominal[untouched])
    # the reported intervention is in acceleration units: ‖(x_safe − x_nom)·μ/m‖
    torch.testing.assert_close(((safe - nominal) * 0.25).norm(dim=-1, keepdim=True), diag["intervention"],
                               atol=1e-5, rtol=1e-4)
    assert bool((safe.abs() <= 2.0).all())
    assert int(td["next", "agents", "contact"].sum()) == 0


def test_rejects_what_it_cannot_shield():
    env = TransformedEnv(VmasEnv(ObstacleNavigationScenario(), num_envs=2, continuous_actions=False), VmasShield())
    with pytest.raises(ValueError, match="continuous actions"):
        _ = env.transform.layer
    with pytest.raises(RuntimeError, match="TransformedEnv"):
        _ = VmasShield().layer
