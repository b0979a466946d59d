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


# (argument, bad value) of VmasShield, refused at construction (before any world is read)
SHIELD_BAD = [
    *[("margin", v) for v in (-0.01, float("nan"), float("inf"), True, "0.01")],
    *[("poles", v) for v in ((2.0,), (2.0, -2.0), (0.0, 2.0), (float("nan"), 2.0), (2.0, float("inf")), 2.0)],
    *[(name, v) for name in ("u_max", "v_max", "drone_radius") for v in (0, -1.0, float("nan"), float("inf"), True)],
    ("team_mode", "paper"),
    ("action_key", ["agents", "action"]), ("safe_action_key", ""), ("diagnostics_key", 3),
]


@pytest.mark.parametrize("name, value", SHIELD_BAD, ids=[f"{n}={v!r}" for n, v in SHIELD_BAD])
def test_shield_refuses_each_bad_argument_at_construction(name, value):
    with pytest.raises(ValueError) as excinfo:
        VmasShield(**{name: value})
    message = str(excinfo.value)
    assert message.startswith(f"VmasShield: {name} must be ") and message.endswith(f"got {value!r}")


@pytest.mark.parametrize("name, value", [("sensing_radius", -1), ("sensing_radius", 0), ("max_neighbours", 0),
                                         ("max_obstacles", 0), ("k_v", 0.0), ("escape_distance", -0.1),
                                         ("slack_mode", "hard")])
def test_shield_checks_the_layer_s_arguments_at_construction_too(name, value):
    with pytest.raises(ValueError) as excinfo:
        VmasShield(**{name: value})
    message = str(excinfo.value)
    assert message.startswith(f"HOCBFSafetyLayer: {name} must be ") and message.endswith(f"got {value!r}")
    with pytest.raises(ValueError, match="VmasShield: out_action_key cannot be set"):
        VmasShield(out_action_key=("agents", "other"))
    with pytest.raises(TypeError, match="sensing_radiuss"):
        VmasShield(sensing_radiuss=1.0)


@pytest.mark.parametrize("name, value", [("group", ""), ("group", None), ("position_key", ("agents", 2)),
                                         ("obstacle_radius_key", []), ("contact_key", None)])
def test_state_refuses_bad_group_and_keys(name, value):
    for cls in (VmasState, VmasShield):
        with pytest.raises(ValueError) as excinfo:
            cls(**{name: value})
        message = str(excinfo.value)
        assert message.startswith(f"{cls.__name__}: {name} must be ") and message.endswith(f"got {value!r}")


def test_shield_accepts_the_edges_and_the_layer_reads_them():
    env = obstacle_env(VmasShield(margin=0, poles=[1, 3], max_obstacles=1, sensing_radius=0.5), num_envs=2)
    kw = env.transform.layer.row_kwargs
    assert kw["margin"] == 0.0 and kw["team_poles"] == (1.0, 3.0) and kw["max_obstacles"] == 1
    assert kw["sensing_radius"] == 0.5
