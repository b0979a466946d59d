"""TargetHold: the nominal action far from the target, a smooth settling law at it."""

import pytest
import torch
from tensordict import TensorDict

from safe_torchrl.envs import DroneScenario, dynamics
from safe_torchrl.hold import TargetHold
from safe_torchrl.models import make_actor

SC = DroneScenario()


def _td(nominal, position, velocity, target):
    return TensorDict({("agents", "nominal_action"): nominal, ("agents", "position"): position,
                       ("agents", "velocity"): velocity, ("agents", "target"): target}, nominal.shape[:-2])


@pytest.mark.parametrize("dim", [2, 3])
def test_at_its_target_a_drone_settles_with_ever_smaller_action_changes(dim):
    """Closed loop in the simulator's own step from any state within ζ and a small speed, under a
    bang-bang nominal (what the learned 3-D actor does): it stays within ζ and ‖Δu‖ decays."""
    g = torch.Generator().manual_seed(dim)
    hold = TargetHold.from_scenario(SC)
    n = 512
    target = torch.rand(n, 1, dim, generator=g) * SC.world_size
    direction = torch.nn.functional.normalize(torch.randn(n, 1, dim, generator=g), dim=-1)
    p = target + direction * torch.rand(n, 1, 1, generator=g) * 0.5 * SC.target_tolerance
    v = torch.nn.functional.normalize(torch.randn(n, 1, dim, generator=g), dim=-1) * 1e-3  # 1 m/s
    previous, changes = None, []
    for t in range(60):
        bang = SC.u_max * (1 - 2 * (torch.rand(n, 1, dim, generator=g) < 0.5).float())
        u = hold(_td(bang, p, v, target))["agents", "nominal_action"]
        if previous is not None:
            changes.append(float((u - previous).norm(dim=-1).max()))
        previous = u
        p, v = dynamics.integrate(p, v, u, SC.dt, SC.v_max)
        assert float((p - target).norm(dim=-1).max()) <= SC.target_tolerance, t
    assert changes[-1] < 1e-3 * SC.u_max and changes[-1] < changes[5] < changes[0]  # the bang-bang is gone


def test_far_from_the_target_the_nominal_passes_untouched_and_between_the_radii_it_blends():
    hold = TargetHold(u_max=0.02, dt=0.5, tolerance=0.01, radii=(1.0, 3.0))
    nominal = torch.tensor([[[0.02, -0.01]]] * 3)
    target = torch.zeros(3, 1, 2)
    position = torch.tensor([[[0.5, 0.0]], [[0.02, 0.0]], [[0.03, 0.0]]])  # far, halfway, at r_out
    out = hold(_td(nominal.clone(), position, torch.zeros(3, 1, 2), target))["agents", "nominal_action"]
    assert torch.equal(out[0], nominal[0]) and torch.equal(out[2], nominal[2])
    held = (-hold.k_p * position[1]).clamp(-0.02, 0.02)
    assert torch.allclose(out[1], 0.5 * nominal[1] + 0.5 * held)


@pytest.mark.parametrize("kwargs, message", [({"radii": (2.0, 1.0)}, "radii"), ({"radii": (-1.0, 1.0)}, "radii"),
                                             ({"omega_dt": 0.0}, "omega_dt"), ({"omega_dt": 1.5}, "omega_dt")])
def test_bad_arguments_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TargetHold(u_max=0.02, dt=0.5, tolerance=0.01, **kwargs)


def test_make_actor_puts_the_hold_last_before_the_shield_and_old_configs_have_none():
    from omegaconf import OmegaConf

    from safe_torchrl.training import upgrade_config

    actor, _ = make_actor(SC, target_hold=(1.0, 2.0))
    assert [type(m).__name__ for m in actor][-2:] == ["TargetHold", "HOCBFSafetyLayer"]
    old = OmegaConf.create({"env": {"observation": "route"}, "model": {"route_assist": [15, 60]},
                            "shield": {"rows": "discrete"}})
    assert upgrade_config(old).model.target_hold is None  # runs from before the hold have none
