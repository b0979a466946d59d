"""HOCBFSafetyLayer and HOCBFSafetyTransform: projection properties, gradients, keys, specs."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs.utils import check_env_specs

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.safety import HOCBFSafetyLayer, HOCBFSafetyTransform, hocbf_rows

SC = DroneScenario()


def _state(batch=256, seed=0, sc=SC):
    env = MultiDroneEnv(sc, num_envs=batch, seed=seed)
    td = env.reset()
    g = torch.Generator().manual_seed(seed)
    # random velocities so barrier rows are active in many states
    td["agents", "velocity"] = (torch.rand(td["agents", "velocity"].shape, generator=g) * 2 - 1) * sc.v_max * 0.7
    return td.to_tensordict()


def test_safe_nominal_action_is_returned_unchanged():
    layer = HOCBFSafetyLayer.from_scenario(SC)
    td = _state()
    td["agents", "velocity"].zero_()
    td["agents", "nominal_action"] = torch.zeros_like(td["agents", "position"])
    out = layer(td)
    torch.testing.assert_close(out["agents", "action"], td["agents", "nominal_action"], atol=1e-7, rtol=0)
    assert out["agents", "shield", "slack"].eq(0).all()
    assert out["agents", "shield", "intervention"].max() < 1e-7
    assert out["agents", "shield", "qp_ok"].all()


def test_without_slack_every_barrier_row_holds_and_box_is_respected():
    layer = HOCBFSafetyLayer.from_scenario(SC)
    td = _state(batch=1024, seed=1)
    g = torch.Generator().manual_seed(3)
    td["agents", "nominal_action"] = (torch.rand(td["agents", "position"].shape, generator=g) * 2 - 1) * SC.u_max * 3
    out = layer(td)
    u = out["agents", "action"].double()
    assert (u.abs() <= SC.u_max * (1 + 1e-6)).all()
    G, h = layer.rows(td["agents", "position"].double(), td["agents", "velocity"].double(),
                      td["obstacles", "position"].double(), td["obstacles", "radius"].double())
    slack = out["agents", "shield", "slack"].double()
    lhs = (G[..., :-1] * u.unsqueeze(-2)).sum(-1) + G[..., -1] * slack
    assert (lhs <= h + 1e-6).all()  # every row holds with the reported slack
    no_slack = slack.squeeze(-1) == 0
    assert no_slack.float().mean() > 0.5
    barrier = G[..., -1] != 0
    assert ((G[..., :-1] * u.unsqueeze(-2)).sum(-1) <= h + 1e-6)[no_slack.unsqueeze(-1).expand_as(barrier) & barrier].all()
    assert out["agents", "shield", "qp_ok"].all()


def test_gradients_flow_through_the_layer_and_stop_in_filter_mode():
    td = _state(batch=16, seed=2)
    nominal = ((torch.rand(16, 3, 2, dtype=torch.float64) * 2 - 1) * SC.u_max * 2).requires_grad_()
    td = td.apply(lambda x: x.double() if x.is_floating_point() else x)
    layer = HOCBFSafetyLayer.from_scenario(SC)
    state = [td.get(k) for k in layer.state_keys]
    assert torch.autograd.gradcheck(lambda u: layer.project(u, *state)["action"], (nominal,), atol=1e-6)
    out = layer.project(nominal, *state)["action"]
    (grad,) = torch.autograd.grad(out.sum(), nominal)
    assert grad.abs().sum() > 0
    filt = HOCBFSafetyLayer.from_scenario(SC, differentiable=False).project(nominal, *state)["action"]
    assert not filt.requires_grad
    torch.testing.assert_close(filt, out.detach())


def test_layer_after_an_actor_in_a_tensordict_sequential():
    env = MultiDroneEnv(SC, num_envs=8, seed=0)
    actor = TensorDictModule(torch.nn.Linear(SC.observation_size, 2), in_keys=[("agents", "observation")],
                             out_keys=[("agents", "nominal_action")])
    policy = TensorDictSequential(actor, HOCBFSafetyLayer.from_scenario(SC))
    td = env.rollout(20, policy)
    assert td["agents", "nominal_action"].shape == td["agents", "action"].shape == (8, 20, 3, 2)


def test_bad_inputs_raise_clear_errors():
    layer = HOCBFSafetyLayer.from_scenario(SC)
    td = _state(batch=4)
    td["agents", "nominal_action"] = torch.full((4, 3, 2), float("nan"))
    with pytest.raises(ValueError, match="NaN"):
        layer(td)
    td["agents", "nominal_action"] = torch.zeros(4, 3, 3)
    with pytest.raises(ValueError, match="shape"):
        layer(td)
    del td["agents", "nominal_action"]
    with pytest.raises(KeyError, match="nominal_action"):
        layer(td)
    with pytest.raises(ValueError, match="k1 and k2"):
        HOCBFSafetyLayer.from_scenario(SC, k1=1.0)
    with pytest.raises(ValueError, match="backend"):
        HOCBFSafetyLayer.from_scenario(SC, backend="osqp")


@pytest.mark.parametrize("dim", [2, 3])
def test_transform_specs_keys_and_nominal_action_kept(dim):
    sc = DroneScenario(dim=dim)
    env = MultiDroneEnv(sc, num_envs=8, seed=0).append_transform(HOCBFSafetyTransform.from_scenario(sc))
    check_env_specs(env)
    # a policy that pushes hard: the executed action differs from the policy's own
    policy = TensorDictModule(lambda p, o: (o[..., :1, :] - p).sign() * 3 * sc.u_max,
                              in_keys=[("agents", "position"), ("obstacles", "position")], out_keys=[("agents", "action")])
    td = env.rollout(40, policy)
    nominal, safe = td["agents", "action"], td["next", "agents", "safe_action"]
    assert nominal.abs().max() == pytest.approx(3 * sc.u_max)  # kept as the policy wrote it
    assert safe.abs().max() <= sc.u_max * (1 + 1e-5)
    assert td["next", "agents", "shield", "intervention"].max() > 0
    assert not td["next", "agents", "info", "collision_obstacle"].any()


def test_transform_works_on_other_key_names():
    sc = SC
    layer = HOCBFSafetyLayer.from_scenario(sc, action_key="u", position_key="p", velocity_key="v",
                                           obstacle_position_key="o", obstacle_radius_key="r", diagnostics_key="diag")
    t = HOCBFSafetyTransform(layer, action_key="u", safe_action_key="u_safe")
    td = _state(batch=4)
    other = TensorDict({"u": torch.full((4, 3, 2), 0.05), "p": td["agents", "position"], "v": td["agents", "velocity"],
                        "o": td["obstacles", "position"], "r": td["obstacles", "radius"]}, batch_size=[4])
    out = t(other)
    assert out["u_safe"].abs().max() <= sc.u_max * (1 + 1e-5) and ("diag", "slack") in out.keys(True)
    inv = t.inv(other)
    assert torch.equal(inv["u"], out["u_safe"]) and other["u"].eq(0.05).all()
