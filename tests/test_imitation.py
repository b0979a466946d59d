"""Route imitation (``optim.imitation``): its target a* is the route follower's action in the network's own
action space (after the actor's chain it *is* the follower's action), the loss is the share-weighted squared
error that the route assist's share defines (0 where the way is open), and its gradient reaches the network
only."""

import pytest
import torch

from safe_torchrl.assist import RouteAssist
from safe_torchrl.envs import DroneScenario
from safe_torchrl.envs.frames import from_frame, heading_frame
from torchrl.objectives import DDPGLoss

from safe_torchrl.envs import MultiDroneEnv
from safe_torchrl.imitation import RouteImitationDDPGLoss, RouteImitationLoss
from safe_torchrl.models import FrameToWorld, VelocitySetpoint, make_actor, make_critic
from safe_torchrl.training import make_ddpg_loss

from test_assist import BLEND, _batch


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("action", ["velocity", "acceleration"])
def test_the_target_through_the_actors_chain_is_the_route_followers_action(dim, action):
    sc = DroneScenario(dim=dim, n_obstacles=4, observation="route")
    td, (p, v, t, o, u) = _batch(sc, batch=1024, seed=dim)
    assist = RouteAssist.from_scenario(sc, blend=BLEND)  # its follower is the one imitated
    route = td["agents", "observation"][..., -dim:]
    way = from_frame(heading_frame(p, t), route)
    # velocities near the follower's desired one (way · speed), where its action is off the box's faces
    speed = ((2 * 0.5 * sc.u_max * (t - p).norm(dim=-1, keepdim=True)).sqrt()).clamp(max=sc.v_max)
    v = way * speed + 0.5 * sc.u_max * (2 * torch.rand(v.shape, generator=torch.Generator().manual_seed(1)) - 1)
    td.set(("agents", "velocity"), v)
    actor, _ = make_actor(sc, action=action, route_assist=None)
    imitation = RouteImitationLoss.from_scenario(actor[:2], sc, action=action, blend=BLEND)
    expert, share = imitation.target(*(td.get(k) for k in imitation.state_keys))
    assert expert.abs().amax() <= sc.u_max * (1 + 1e-6)  # inside the network's box ±u_max
    td.set(("agents", "frame_action"), expert)
    chain = [FrameToWorld(sc.u_max, route_key=("agents", "observation"))]
    if action == "velocity":
        chain.append(VelocitySetpoint(sc.u_max, sc.v_max))
    for module in chain:
        module(td)
    follow = assist.follower.action(p, v, t, way=way)
    got = td["agents", "nominal_action"]
    # the follower clips each axis, the chain scales into the box: they agree wherever neither saturates
    free = (follow.abs().amax(-1) < 0.999 * sc.u_max) & (got.abs().amax(-1) < 0.999 * sc.u_max)
    assert free.float().mean() > 0.5
    torch.testing.assert_close(got[free], follow[free], atol=2e-5 * sc.u_max, rtol=1e-4)  # float32 rotations
    torch.testing.assert_close(share, assist.share(route))


def test_the_loss_is_the_share_weighted_error_and_trains_the_network_only():
    sc = DroneScenario(n_obstacles=4, observation="route")
    td, _ = _batch(sc, batch=512, seed=7)
    actor, layer = make_actor(sc)
    imitation = RouteImitationLoss.from_scenario(actor[:2], sc, blend=BLEND)
    out = imitation(td)
    expert, share = imitation.target(*(td.get(k) for k in imitation.state_keys))
    with torch.no_grad():
        action = actor[:2](td.clone())["agents", "frame_action"]
    want = (share * ((action - expert) / sc.u_max).square().sum(-1, keepdim=True)).mean()
    torch.testing.assert_close(out["loss_imitation"].detach(), want)
    assert 0 < float(out["imitation_share"]) < 1  # random scenes: some drones blocked, most not
    assert ("agents", "frame_action") not in td.keys(True)  # the batch is not written to
    out["loss_imitation"].backward()
    grads = [p.grad for p in actor[0].parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in grads)
    assert all(p.grad is None for p in layer.parameters())


def test_the_loss_is_zero_where_the_way_is_open():
    sc = DroneScenario(n_drones=1, n_obstacles=0, observation="route")  # nothing blocks: θ = 0 everywhere
    td, _ = _batch(sc, batch=64)
    actor, _ = make_actor(sc)
    assert float(RouteImitationLoss.from_scenario(actor[:2], sc)(td)["loss_imitation"]) == 0.0


def test_bad_arguments_are_refused():
    sc = DroneScenario(observation="route")
    actor, _ = make_actor(sc)
    with pytest.raises(ValueError, match="action must be"):
        RouteImitationLoss.from_scenario(actor[:2], sc, action="jerk")
    with pytest.raises(ValueError, match="blend must be"):
        RouteImitationLoss.from_scenario(actor[:2], sc, blend=(60.0, 15.0))
    paper = DroneScenario(observation="paper")
    with pytest.raises(ValueError, match="observation='route'"):
        RouteImitationLoss.from_scenario(make_actor(paper, route_assist=None)[0][:2], paper)


def _transitions(sc, actor, seed=3):
    env = MultiDroneEnv(sc, num_envs=16, seed=seed)
    with torch.no_grad():
        return env.rollout(20, actor, break_when_any_done=False).reshape(-1)


def test_the_ddpg_loss_reads_the_imitation_from_its_own_actor_pass():
    """RouteImitationDDPGLoss's loss_actor + loss_imitation is regularise()'s objective, value and gradient,
    from one pass of the network; the target actor's pass is never read; the state dict is DDPGLoss's."""
    torch.manual_seed(0)
    sc = DroneScenario(n_obstacles=4, observation="route")
    actor, _ = make_actor(sc)
    critic = make_critic(sc)
    data = _transitions(sc, actor)
    imitation = RouteImitationLoss.from_scenario(actor[:2], sc, blend=BLEND)
    fused = make_ddpg_loss(actor, critic, 0.95, imitation, 0.4)
    plain = make_ddpg_loss(actor, critic, 0.95)
    assert isinstance(fused, RouteImitationDDPGLoss) and type(plain) is DDPGLoss
    weights = [w for w in fused.actor_network_params.flatten_keys().values() if w.requires_grad]

    out = fused(data.clone())
    total = out["loss_actor"] + out["loss_imitation"]
    want, error = imitation.regularise(plain(data.clone())["loss_actor"], data.clone(), 0.4)
    torch.testing.assert_close(total, want)
    torch.testing.assert_close(out["imitation_error"], error.detach())
    assert float(out["imitation_share"]) > 0 and float(out["imitation_error"]) > 0  # the term is not empty
    for got, ref in zip(torch.autograd.grad(total, weights), torch.autograd.grad(want, weights)):
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-7)
    assert set(fused.state_dict()) == set(plain.state_dict())  # checkpoints and resume unchanged

    with torch.no_grad():  # another target actor changes the value loss, not what the imitation reads
        for p in fused.target_actor_network_params.flatten_keys().values():
            p.add_(0.5 * torch.randn_like(p))
    moved = fused(data.clone())
    torch.testing.assert_close(moved["imitation_error"], out["imitation_error"])
    assert not torch.allclose(moved["loss_value"], out["loss_value"])


def test_the_ddpg_loss_refuses_an_imitation_of_another_network():
    sc = DroneScenario(observation="route")
    actor, _ = make_actor(sc)
    other, _ = make_actor(sc)
    with pytest.raises(ValueError, match="not part of the actor"):
        make_ddpg_loss(actor, make_critic(sc), 0.95, RouteImitationLoss.from_scenario(other[:2], sc), 0.4)
    with pytest.raises(ValueError, match="weight must be >= 0"):
        make_ddpg_loss(actor, make_critic(sc), 0.95, RouteImitationLoss.from_scenario(actor[:2], sc), -1.0)


def test_the_module_imports_after_a_ddpg_loss_exists():
    """tensordict turns DDPGLoss.out_keys into a property at its first instance: the keys RouteImitationDDPGLoss
    builds on (read at import) must be DDPGLoss's list either way."""
    from safe_torchrl.imitation import _ddpg_out_keys
    sc = DroneScenario(observation="route")
    actor, _ = make_actor(sc)
    loss = make_ddpg_loss(actor, make_critic(sc), 0.95)  # a DDPGLoss instance exists
    assert isinstance(DDPGLoss.__dict__["out_keys"], property)
    assert _ddpg_out_keys() == list(loss.out_keys) and "loss_actor" in _ddpg_out_keys()
