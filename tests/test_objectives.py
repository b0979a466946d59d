"""SafeDDPGLoss: exactly DDPGLoss at its defaults; each penalty is the term it documents."""

from __future__ import annotations

import pytest
import torch
from torchrl.objectives import DDPGLoss, ValueEstimators

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.models import KEYS, make_actor, make_critic
from safe_torchrl.objectives import SafeDDPGLoss

KEY_ARGS = dict(state_action_value=KEYS["value"], reward=("agents", "reward"), done=("agents", "done"),
                terminated=("agents", "terminated"))


def _setup(cls, **kw):
    torch.manual_seed(0)
    sc = DroneScenario()
    actor, _ = make_actor(sc, "hocbf")
    loss = cls(actor, make_critic(sc), delay_actor=True, delay_value=True, **kw)
    loss.set_keys(**KEY_ARGS)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.95)
    env = MultiDroneEnv(sc, num_envs=8, seed=0)
    with torch.no_grad():
        data = env.rollout(20, actor, break_when_any_done=False).reshape(-1)
    return sc, actor, loss, data


def test_defaults_are_ddpg_loss():
    *_, base, data = _setup(DDPGLoss)
    *_, safe, _ = _setup(SafeDDPGLoss)
    a, b = base(data.clone()), safe(data.clone())
    for key in ("loss_actor", "loss_value"):
        assert torch.equal(a[key], b[key])
    assert float(b["loss_intervention"]) == 0.0 and float(b["loss_saturation"]) == 0.0


@pytest.mark.parametrize("which", ["intervention", "saturation"])
def test_each_penalty_is_the_documented_term(which):
    coef = 0.7
    kw = {"intervention_coef": coef} if which == "intervention" else {"saturation_coef": coef}
    sc, actor, loss, data = _setup(SafeDDPGLoss, u_scale=DroneScenario().u_max, **kw)
    *_, plain, _ = _setup(SafeDDPGLoss)
    out, ref = loss(data.clone()), plain(data.clone())
    with torch.no_grad():
        td = actor(data.clone())
    if which == "intervention":
        gap = (td["agents", "action"] - td["agents", "nominal_action"]) / sc.u_max
        expected = coef * gap.square().sum(-1).mean()
    else:
        expected = coef * td["agents", "action_param"].square().sum(-1).mean()
    assert float(expected) > 0
    assert torch.allclose(out[f"loss_{which}"], expected, rtol=1e-5)
    assert torch.allclose(out["loss_actor"] - ref["loss_actor"], expected, rtol=1e-4, atol=1e-7)


def test_bad_coefficients_are_rejected():
    sc = DroneScenario()
    actor, _ = make_actor(sc, "hocbf")
    for kw in ({"intervention_coef": -1.0}, {"saturation_coef": -0.1}, {"u_scale": 0.0}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            SafeDDPGLoss(actor, make_critic(sc), **kw)
