"""The route assist (``model.route_assist``): the nominal action is the actor's where the way is
open, the route follower's where the route turns from the target by more than θ₁, linear in the
turn between; it reads the route the observation carries; its gradient to the actor is (1 − s);
and a greedy actor behind it gets out of the pocket the shield alone parks it in."""

import math

import pytest
import torch
from tensordict import TensorDict

from safe_torchrl.assist import RouteAssist
from safe_torchrl.baselines import GoToTargetController
from safe_torchrl.envs import DroneScenario, encode_observation
from safe_torchrl.envs.route import route_direction
from safe_torchrl.envs.simulator import DroneSimulator
from safe_torchrl.models import make_actor, make_exploration_policy
from safe_torchrl.safety import HOCBFSafetyLayer

BLEND = (15.0, 60.0)


def _batch(sc, batch=256, seed=0):
    g = torch.Generator().manual_seed(seed)
    rand = lambda *s: sc.world_size * torch.rand(*s, generator=g)  # noqa: E731
    p, t, o = rand(batch, sc.n_drones, sc.dim), rand(batch, sc.n_drones, sc.dim), rand(batch, sc.n_obstacles, sc.dim)
    v = sc.v_max * (2 * torch.rand(batch, sc.n_drones, sc.dim, generator=g) - 1) / math.sqrt(sc.dim)
    u = sc.u_max * (2 * torch.rand(batch, sc.n_drones, sc.dim, generator=g) - 1)
    obs = encode_observation(p, v, t, o, sc.world_size, sc.v_max, "route", target_tolerance=sc.target_tolerance,
                             route_radius=sc.route_radius, route_team_radius=sc.route_team_radius,
                             route_planner=sc.planner)
    td = TensorDict({("agents", "nominal_action"): u, ("agents", "position"): p, ("agents", "velocity"): v,
                     ("agents", "target"): t, ("agents", "observation"): obs}, [batch])
    return td, (p, v, t, o, u)


@pytest.mark.parametrize("dim", [2, 3])
def test_the_blend_follows_the_turn_of_the_route(dim):
    sc = DroneScenario(dim=dim, n_obstacles=4, observation="route")
    td, (p, v, t, o, u) = _batch(sc, batch=1024)
    out = RouteAssist.from_scenario(sc, blend=BLEND)(td.clone())["agents", "nominal_action"]
    # independently: the route from the state (not the observation), its turn, the follower along it
    way = route_direction(p, t, o, sc.route_radius, team_radius=sc.route_team_radius, planner=sc.planner)
    to_target = (t - p) / (t - p).norm(dim=-1, keepdim=True)
    theta = torch.rad2deg(torch.acos((way * to_target).sum(-1, keepdim=True).clamp(-1, 1)))
    follow = GoToTargetController.from_scenario(sc, route_radius=sc.route_radius,
                                                route_team_radius=sc.route_team_radius).action(p, v, t, o)
    share = ((theta - BLEND[0]) / (BLEND[1] - BLEND[0])).clamp(0, 1)
    torch.testing.assert_close(out, (1 - share) * u + share * follow, atol=2e-6, rtol=1e-4)
    open_way, blocked = theta[..., 0] < BLEND[0], theta[..., 0] > BLEND[1]
    assert open_way.sum() > 100 and blocked.sum() > 10 and (~open_way & ~blocked).sum() > 10  # every regime is tested
    assert torch.equal(out[open_way], u[open_way])  # the actor alone where the way is open
    torch.testing.assert_close(out[blocked], follow[blocked], atol=2e-6, rtol=1e-4)  # the follower alone
    assert out.abs().max() <= sc.u_max * (1 + 1e-6)  # a convex blend of two actions in the box


def test_the_gradient_to_the_actor_is_one_minus_the_share():
    sc = DroneScenario(observation="route", n_obstacles=4)
    td, (*_, u) = _batch(sc, batch=64, seed=1)
    assist = RouteAssist.from_scenario(sc, blend=BLEND)
    u = u.clone().requires_grad_(True)
    td["agents", "nominal_action"] = u
    weights = torch.randn_like(u)
    (assist(td)["agents", "nominal_action"] * weights).sum().backward()
    share = assist.share(td["agents", "observation"][..., -sc.dim:])
    torch.testing.assert_close(u.grad, (1 - share) * weights)


def _fly_at_the_wall(assisted: bool, steps: int = 300):
    """One drone whose actor pushes straight at its target, behind two obstacles too close to pass
    between; (distance left, least clearance to the obstacles' contact distance)."""
    sc = DroneScenario(n_drones=1, n_obstacles=2, max_steps=steps, observation="route")
    sim = DroneSimulator(sc, num_envs=1, seed=0)
    sim.reset()
    sim.position, sim.velocity = torch.tensor([[[0.2, 1.0]]]), torch.zeros(1, 1, 2)
    sim.target = torch.tensor([[[1.8, 1.05]]])
    sim.obstacle_position = torch.tensor([[[1.0, 0.78], [1.0, 1.32]]])  # 0.54 apart: no gap for a 0.7 disc
    greedy = GoToTargetController.from_scenario(sc)
    assist, layer = RouteAssist.from_scenario(sc, blend=BLEND), HOCBFSafetyLayer.from_scenario(sc)
    clearance = math.inf
    for _ in range(steps):
        td = TensorDict({("agents", "nominal_action"): greedy.action(sim.position, sim.velocity, sim.target),
                         ("agents", "position"): sim.position, ("agents", "velocity"): sim.velocity,
                         ("agents", "target"): sim.target,
                         ("agents", "observation"): encode_observation(
                             sim.position, sim.velocity, sim.target, sim.obstacle_position, sc.world_size, sc.v_max,
                             "route", target_tolerance=sc.target_tolerance, route_radius=sc.route_radius,
                             route_team_radius=sc.route_team_radius)}, [1])
        u = (assist(td) if assisted else td)["agents", "nominal_action"]
        sim.step(layer.project(u, sim.position, sim.velocity, sim.obstacle_position, sim.obstacle_radius)["action"])
        gap = (sim.position - sim.obstacle_position).norm(dim=-1) - sc.obstacle_contact_distance
        clearance = min(clearance, float(gap.min()))
    return float((sim.target - sim.position).norm()), clearance


def test_a_greedy_actor_behind_the_assist_leaves_the_pocket_the_shield_parks_it_in():
    parked, clear_parked = _fly_at_the_wall(False)
    home, clear_home = _fly_at_the_wall(True)
    assert parked > 0.5  # held at the vertex between the two obstacles
    assert home < DroneScenario().target_tolerance
    assert clear_parked > 0 and clear_home > 0  # the shield still decides: no contact either way


def test_the_actor_puts_the_assist_before_the_noise_and_the_shield():
    sc = DroneScenario(observation="route")
    actor, last = make_actor(sc, "hocbf", hidden=(16,), route_assist=BLEND)
    kinds = [type(m).__name__ for m in actor]
    assert kinds[-2:] == ["RouteAssist", "HOCBFSafetyLayer"] and actor[-2].blend == BLEND
    policy, _ = make_exploration_policy(actor, sc)
    # exploration perturbs the blended nominal action, and the shield still has the last word
    assert [type(m).__name__ for m in policy][-3:] == ["RouteAssist", "AdditiveGaussianModule", "HOCBFSafetyLayer"]
    assert "RouteAssist" not in [type(m).__name__ for m in make_actor(sc, "hocbf", hidden=(16,), route_assist=None)[0]]


def test_bad_assist_arguments_fail_clearly():
    with pytest.raises(ValueError, match="observation='route'"):
        make_actor(DroneScenario(observation="paper"), "none", route_assist=BLEND)
    for blend in [(60.0, 15.0), (-1.0, 30.0), (30.0, 181.0), (30.0, 30.0)]:
        with pytest.raises(ValueError, match="blend"):
            RouteAssist(0.02, 0.1, blend=blend)
