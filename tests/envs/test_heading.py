"""The heading frame: a rotation, pointing at the target; the route observation is invariant and
the route-frame actor equivariant under rotations of the whole scene; gradients pass."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import DDPGLoss

from safe_torchrl.envs import DroneScenario, MultiDroneEnv, encode_observation, from_frame, heading_frame, to_frame
from safe_torchrl.models import FrameToWorld, make_actor, make_critic


def _rotation(dim, angle, dtype=torch.float64):
    c, s = math.cos(angle), math.sin(angle)
    if angle == math.pi / 2:
        c, s = 0.0, 1.0  # exactly: a symmetry of the world box
    if dim == 2:
        return torch.tensor([[c, -s], [s, c]], dtype=dtype)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)  # about z: the 3-D frame's reference axis


def _scene(dim, n=3, m=2, batch=16, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, generator=g, dtype=dtype)  # noqa: E731
    return dict(position=2 * rand(batch, n, dim), velocity=0.2 * rand(batch, n, dim) - 0.1,
                target=2 * rand(batch, n, dim), obstacle_position=2 * rand(batch, m, dim))


@pytest.mark.parametrize("dim", [2, 3])
def test_heading_frame_is_a_rotation_whose_first_axis_points_at_the_target(dim):
    s = _scene(dim, batch=64)
    s["position"][0, 0] = s["target"][0, 0]  # at the target: still a rotation
    if dim == 3:
        s["target"][1, 0] = s["position"][1, 0] + torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)  # straight up: the pole fallback
    frame = heading_frame(s["position"], s["target"])
    eye = torch.eye(dim, dtype=frame.dtype).expand_as(frame)
    torch.testing.assert_close(frame @ frame.transpose(-1, -2), eye)
    torch.testing.assert_close(torch.linalg.det(frame), torch.ones(frame.shape[:-2], dtype=frame.dtype))
    offset = s["target"] - s["position"]
    in_frame = to_frame(frame, offset)
    torch.testing.assert_close(in_frame[..., 0], offset.norm(dim=-1))  # (‖t − p‖, 0, 0)
    torch.testing.assert_close(in_frame[..., 1:], torch.zeros_like(in_frame[..., 1:]))
    torch.testing.assert_close(from_frame(frame, in_frame), offset)


@pytest.mark.parametrize("dim", [2, 3])
def test_route_observation_is_invariant_under_a_rotation_of_the_scene(dim):
    sc = DroneScenario(dim=dim)
    s = _scene(dim, batch=64)
    q = _rotation(dim, 0.7)
    centre = 0.5 * sc.world_size
    turn = lambda x: (x - centre) @ q.T + centre  # noqa: E731  about the world's centre
    args = dict(world_size=sc.world_size, v_max=sc.v_max, target_tolerance=sc.target_tolerance, layout="route",
                route_radius=sc.route_radius, route_team_radius=sc.route_team_radius)
    obs = encode_observation(s["position"], s["velocity"], s["target"], s["obstacle_position"], **args)
    turned = encode_observation(turn(s["position"]), s["velocity"] @ q.T, turn(s["target"]),
                                turn(s["obstacle_position"]), **args)
    assert obs.shape[-1] == sc.observation_size == {2: 26, 3: 36}[dim] + dim
    assert (obs[..., -dim] < 0.999).sum() > 5  # some routes do turn: the check covers them
    torch.testing.assert_close(turned, obs)
    # ... while the paper's world-frame observation is not (it is what the heading frame buys)
    world = encode_observation(s["position"], s["velocity"], s["target"], s["obstacle_position"], sc.world_size,
                               sc.v_max)
    world_turned = encode_observation(turn(s["position"]), s["velocity"] @ q.T, turn(s["target"]),
                                      turn(s["obstacle_position"]), sc.world_size, sc.v_max)
    assert (world - world_turned).abs().max() > 0.1


@pytest.mark.parametrize("action", ["acceleration", "velocity"])
@pytest.mark.parametrize("dim", [2, 3])
def test_route_frame_actor_turns_its_action_with_the_scene(dim, action):
    """Exact equivariance under the world box's own symmetries (quarter turns): the box rescaling
    in FrameToWorld, and the velocity setpoint's clipping to the box, commute with them."""
    sc = DroneScenario(dim=dim)
    torch.manual_seed(0)
    actor, _ = make_actor(sc, "none", route_assist=None, action=action)
    q = _rotation(dim, math.pi / 2, torch.float32)
    centre = 0.5 * sc.world_size
    s = _scene(dim, dtype=torch.float32)
    turned = {k: (x - centre) @ q.T + centre for k, x in s.items() if k != "velocity"}
    turned["velocity"] = s["velocity"] @ q.T

    def act(state):
        obs = encode_observation(state["position"], state["velocity"], state["target"], state["obstacle_position"],
                                 sc.world_size, sc.v_max, "route", target_tolerance=sc.target_tolerance,
                                 route_radius=sc.route_radius, route_team_radius=sc.route_team_radius)
        td = TensorDict({("agents", "observation"): obs, ("agents", "position"): state["position"],
                         ("agents", "velocity"): state["velocity"], ("agents", "target"): state["target"]},
                        batch_size=obs.shape[:1])
        return actor(td)["agents", "nominal_action"].detach()

    a, b = act(s), act(turned)
    assert a.abs().max() > 0.1 * sc.u_max  # a non-trivial action, or the check below says nothing
    torch.testing.assert_close(b, a @ q.T, rtol=1e-4, atol=1e-7)
    assert a.abs().max() <= sc.u_max * (1 + 1e-6)


def test_frame_to_world_stays_in_the_box_and_keeps_the_direction():
    td_in = torch.tensor([[0.02, 0.02], [0.01, -0.005], [0.0, 0.0]])
    position = torch.zeros(3, 2)
    target = torch.tensor([[1.0, 1.0], [0.0, 1.0], [-1.0, 0.0]])
    td = TensorDict({("agents", "frame_action"): td_in, ("agents", "position"): position,
                     ("agents", "target"): target}, [])
    out = FrameToWorld(u_max=0.02)(td)["agents", "nominal_action"]
    assert out.abs().max() <= 0.02 + 1e-15
    world = from_frame(heading_frame(position, target), td_in)
    cos = (out * world).sum(-1) / (out.norm(dim=-1) * world.norm(dim=-1)).clamp_min(1e-30)
    torch.testing.assert_close(cos[:2], torch.ones(2))
    torch.testing.assert_close(out[1], world[1])  # already inside the box: unchanged
    torch.testing.assert_close(out[0], torch.tensor([0.0, 0.02]))  # the corner (1, 1)·0.02 turned by 45°, scaled
    torch.testing.assert_close(out[2], torch.zeros(2))


def test_ddpg_losses_backpropagate_through_the_frame_the_assist_and_the_shield():
    sc = DroneScenario(max_steps=4)
    actor, _ = make_actor(sc, "hocbf")
    critic = make_critic(sc)
    loss = DDPGLoss(actor, critic)
    loss.set_keys(state_action_value=("agents", "state_action_value"), reward=("agents", "reward"),
                  done=("agents", "done"), terminated=("agents", "terminated"))
    data = MultiDroneEnv(sc, num_envs=4, seed=0).rollout(4, actor, break_when_any_done=False).reshape(-1)
    out = loss(data)
    out["loss_actor"].backward()
    grads = [p.grad for p in actor.parameters() if p.grad is not None]
    assert grads and sum(float(g.abs().sum()) for g in grads) > 0
    # the critic reads each drone's safe action in that drone's frame
    critic(data)
    frame = heading_frame(data["agents", "position"], data["agents", "target"])
    torch.testing.assert_close(data["agents", "action_in_frame"], to_frame(frame, data["agents", "action"]))
