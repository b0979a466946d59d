"""Route imitation (``optim.imitation``): its target a* is the route follower's action in the network's own
action space (after the actor's chain it *is* the follower's action), the loss is the share-weighted squared
error that the route assist's share defines (0 where the way is open), and its gradient reaches the network
only."""

import pytest
import torch

from safe_torchrl.assist import RouteAssist
from safe_torchrl.envs import DroneScenario
from safe_torchrl.envs.frames import from_frame, heading_frame
from safe_torchrl.imitation import RouteImitationLoss
from safe_torchrl.models import FrameToWorld, VelocitySetpoint, make_actor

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
