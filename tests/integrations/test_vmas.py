"""The shield on a second simulator: VMAS through TorchRL's VmasEnv.

From safe starts, shielded uniformly random and adversarial actions must never bring two bodies
into contact (centre distance < sum of radii, computed from the VMAS state after every step);
the same runs without the shield must have contacts, so the check can fail. The share of
agent-steps with slack is printed (``pytest -s``). The count itself is exact for rotated Box,
Line and hollow Box landmarks (checked against an independent distance and VMAS's own collision
force), and VmasState counts scripted agents, which the shield refuses.
"""

import math

import pytest

pytest.importorskip("vmas", reason="vmas is an optional extra (pip install 'safe_torchrl[vmas]'); the VMAS adapter cannot be tested without it")

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.libs.vmas import VmasEnv
from torchrl.envs.utils import check_env_specs
from vmas.simulator.core import Agent, Box, Landmark, Line, Sphere, World
from vmas.simulator.scenario import BaseScenario
from vmas.simulator.utils import LINE_MIN_DIST

from safe_torchrl.integrations.vmas import (
    DEFAULT_MARGIN,
    ObstacleNavigationScenario,
    VmasShield,
    VmasState,
    clearance,
    contacts,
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


def test_the_vmas_shield_is_an_hocbf_transform_with_its_intervention_penalty():
    """VmasShield is an HOCBFSafetyTransform (its data path and penalty are the transform's): the same scenes and
    actions with λ = 1 lower each agent's reward by exactly λ·intervention²/u_max², and by 0 where it did not act."""
    from safe_torchrl.safety import HOCBFSafetyTransform

    def run(penalty):
        env = obstacle_env(VmasShield(intervention_penalty=penalty), num_envs=8, seed=3)
        return env, rollout(env, "nearest", 40)

    assert isinstance(VmasShield(), HOCBFSafetyTransform)
    (env, plain), (_, taught) = run(0.0), run(1.0)
    u_max = env.transform.layer.row_kwargs["u_max"]
    term = plain["next", "agents", "shield", "intervention"].square() / u_max**2
    reward = ("next", "agents", "reward")
    torch.testing.assert_close(taught[reward], plain[reward] - term, atol=1e-6, rtol=0)
    assert bool((term > 0).any())
    with pytest.raises(TypeError, match="reads its scene from the VMAS world"):
        VmasShield.from_scenario(None)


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


# ---------------------------------------------------------------------------------------------- exact shapes
AGENT_RADIUS = 0.1
#: name: (shape, centre, rotation); far apart, so each env's agent meets one landmark at most
SHAPES = {
    "box": (lambda: Box(length=0.6, width=0.2), (-3.0, 0.0), 0.5),
    "line": (lambda: Line(length=0.8), (3.0, 0.0), 1.0),
    "hollow": (lambda: Box(length=0.6, width=0.5, hollow=True), (0.0, 3.0), -0.7),
    "ghost": (lambda: Sphere(0.2), (0.0, -3.0), 0.0),  # collides with nothing: its collision_filter refuses all
}


def _hold_still(agent, world):
    agent.action.u = torch.zeros(world.batch_dim, 2, device=world.device)


class ShapesScenario(BaseScenario):
    """One agent per env at ``agent_pos`` [B, 2] among the static landmarks of ``SHAPES``.

    ``pusher_pos`` [B, 2] adds a scripted agent ("pusher", first in the world) there; ``box_agent``
    makes the agent a Box. No reward, never done."""

    def make_world(self, batch_dim, device, agent_pos, pusher_pos=None, box_agent=False):
        world = World(batch_dim, device)
        self.agent_pos, self.pusher_pos = agent_pos, pusher_pos
        if pusher_pos is not None:
            world.add_agent(Agent(name="pusher", shape=Sphere(AGENT_RADIUS), action_script=_hold_still))
        world.add_agent(Agent(name="agent", shape=Box(0.2, 0.1) if box_agent else Sphere(AGENT_RADIUS)))
        for name, (shape, _, _) in SHAPES.items():
            world.add_landmark(Landmark(name=name, shape=shape(), collide=True, movable=False,
                                        **(dict(collision_filter=lambda e: False) if name == "ghost" else {})))
        return world

    def reset_world_at(self, env_index=None):
        b = self.world.batch_dim
        for landmark, (_, centre, rot) in zip(self.world.landmarks, SHAPES.values()):
            landmark.set_pos(torch.tensor(centre).expand(b, 2), batch_index=None)
            landmark.set_rot(torch.full((b, 1), rot), batch_index=None)
        placed = zip(self.world.agents, [self.pusher_pos, self.agent_pos][-len(self.world.agents):])
        for agent, pos in placed:
            agent.set_pos(pos if env_index is None else pos[env_index], batch_index=env_index)

    def observation(self, agent):
        return agent.state.pos

    def reward(self, agent):
        return torch.zeros(self.world.batch_dim, device=self.world.device)


def shapes_env(transform, agent_pos, **kwargs):
    return TransformedEnv(VmasEnv(ShapesScenario(), num_envs=len(agent_pos), seed=0, agent_pos=agent_pos, **kwargs),
                          transform)


def place(name, local):
    """World positions of points given in the frame of landmark ``name`` ([K, 2] → [K, 2], float32)."""
    _, centre, rot = SHAPES[name]
    c, s = math.cos(rot), math.sin(rot)
    q = torch.as_tensor(local, dtype=torch.float64)
    return (torch.tensor(centre, dtype=torch.float64) + q @ torch.tensor([[c, s], [-s, c]], dtype=torch.float64)).float()


def segment_distance(p, a, b):
    """[K]: distance from the points p [K, 2] to the segment a–b, by projection (float64)."""
    ab = b - a
    t = (((p - a) @ ab) / (ab @ ab)).clamp(0, 1)
    return torch.linalg.vector_norm(p - (a + t.unsqueeze(-1) * ab), dim=-1)


def analytic_distance(name, p):
    """[K]: the distance from the points p to landmark ``name``'s true shape, built from its corners
    (an independent construction: the module works in the landmark's frame)."""
    p = p.double()
    _, centre, rot = SHAPES[name]
    shape = SHAPES[name][0]()
    c = torch.tensor(centre, dtype=torch.float64)
    axis = torch.tensor([math.cos(rot), math.sin(rot)], dtype=torch.float64)  # VMAS: length along state.rot
    if isinstance(shape, Line):
        return segment_distance(p, c - axis * shape.length / 2, c + axis * shape.length / 2)
    across = torch.tensor([-axis[1], axis[0]])
    corners = [c + sx * axis * shape.length / 2 + sy * across * shape.width / 2
               for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]  # counter-clockwise
    edges = torch.stack([segment_distance(p, corners[k], corners[(k + 1) % 4]) for k in range(4)], -1).amin(-1)
    cross = torch.stack([(corners[(k + 1) % 4] - corners[k])[0] * (p - corners[k])[:, 1]
                         - (corners[(k + 1) % 4] - corners[k])[1] * (p - corners[k])[:, 0] for k in range(4)], -1)
    inside = (cross > 0).all(-1)
    return edges if shape.hollow else torch.where(inside, torch.zeros_like(edges), edges)


def analytic_clearance(p):
    """[K]: r subtracted from the nearest collidable landmark's distance, less VMAS's skin (all Box/Line)."""
    gaps = [analytic_distance(name, p) - AGENT_RADIUS - LINE_MIN_DIST for name in ("box", "line", "hollow")]
    return torch.stack(gaps, -1).amin(-1)


#: (landmark, point in its frame, contact); the first of each kind lies inside the landmark's
#: circumscribed circle (+ r) and clear of its true shape
CASES = [
    ("box", (0.0, 0.25), False),      # 0.15 from the long side; 0.25 from the centre < 0.316 + 0.1
    ("box", (0.35, 0.22), False),     # 0.13 from a corner; 0.413 from the centre
    ("box", (0.1, 0.15), True),       # 0.05 from the long side
    ("box", (0.2, 0.03), True),       # the centre inside the box
    ("box", (0.0, 0.203), True),      # 0.103: past r, inside VMAS's skin (r + 4/600)
    ("line", (0.0, 0.15), False),     # 0.15 beside it; 0.15 from the centre < 0.4 + 0.1
    ("line", (0.47, 0.1), False),     # 0.122 off its end; 0.48 from the centre
    ("line", (0.45, 0.02), True),     # 0.054 off its end
    ("line", (-0.2, -0.06), True),    # 0.06 beside it
    ("line", (0.1, 0.104), True),     # inside VMAS's skin
    ("hollow", (0.0, 0.0), False),    # inside the frame, 0.25 from its nearest side
    ("hollow", (0.22, 0.05), True),   # inside, 0.08 from a side
    ("hollow", (0.0, 0.3), True),     # outside, 0.05 from a side
    ("ghost", (0.05, 0.0), False),    # on a landmark whose collision_filter refuses everything
]


def zero_step(env, td):
    """One step with no action: VMAS's collision force is then the only thing that moves an agent at rest."""
    td["agents", "action"] = torch.zeros(env.full_action_spec["agents", "action"].shape)
    return env.step(td)


def test_box_and_line_contacts_are_exact_and_vmas_pushes_exactly_there():
    cases = torch.cat([place(name, [local]) for name, local, _ in CASES])
    expected = torch.tensor([contact for _, _, contact in CASES])
    g = torch.Generator().manual_seed(0)  # and a cloud around each collidable landmark
    cloud = torch.cat([place(name, (torch.rand(200, 2, generator=g, dtype=torch.float64) - 0.5) * 1.4)
                       for name in ("box", "line", "hollow")])
    env = shapes_env(VmasState(), torch.cat([cases, cloud]))
    td = env.reset()
    world, k = env.transform.world, len(CASES)
    gap, contact = td["agents", "clearance"][:, 0, 0], td["agents", "contact"][:, 0, 0]
    s = world_state(world)
    assert s["obstacle_shape"] == ("Box", "Line", "Box", "Sphere")
    assert s["obstacle_hollow"].tolist() == [False, False, True, False]

    # the hand-picked cases, against their analytic distance
    assert contact[:k].tolist() == expected.tolist()
    torch.testing.assert_close(gap[:k].double(), analytic_clearance(cases), atol=1e-5, rtol=0)
    # the circumscribed circle (the shield's obstacle radius, a hand-made disc state) would see
    # contact in every first case of each kind: the count does not use it
    discs = {key: s[key] for key in ("position", "agent_radius", "collide", "obstacle_position", "obstacle_radius")}
    as_discs = contacts(world, discs)[:, 0]
    assert as_discs[[0, 1, 5, 6, 10, 13]].all() and not contact[[0, 1, 5, 6, 10, 13]].any()
    torch.testing.assert_close(td["obstacles", "radius"][0], torch.tensor([math.hypot(0.3, 0.1), 0.4,
                                                                            math.hypot(0.3, 0.25), 0.2]))

    # the cloud: the same distance everywhere
    torch.testing.assert_close(gap[k:].double(), analytic_clearance(cloud), atol=1e-5, rtol=0)
    assert 0 < int(contact[k:].sum()) < len(cloud)
    # VMAS's own tests: its is_overlapping on the solid shapes (it has no hollow box), and its
    # collision force, which moves an agent at rest exactly where the count says contact
    overlapping = world.is_overlapping(world.agents[0], world.landmarks[0]) | \
        world.is_overlapping(world.agents[0], world.landmarks[1])
    solid = torch.tensor([name in ("box", "line") for name, _, _ in CASES] + [True] * 400 + [False] * 200)
    assert torch.equal(overlapping[solid], contact[solid])
    zero_step(env, td)
    pushed = torch.linalg.vector_norm(world.agents[0].state.vel, dim=-1) > 0
    clear_of_round_off = gap.abs() > 1e-4
    assert torch.equal(pushed[clear_of_round_off], contact[clear_of_round_off])
    assert bool(clear_of_round_off[:k].all())


def test_state_counts_scripted_agents_as_bodies_and_the_shield_refuses_them():
    agent_pos = place("ghost", [(0.0, 2.0)] * 4)  # clear of every landmark
    pusher_pos = agent_pos + torch.tensor([[0.15, 0.0], [0.25, 0.0], [0.0, -0.19], [0.0, 0.21]])  # r + r = 0.2
    env = shapes_env(VmasState(), agent_pos, pusher_pos=pusher_pos)
    check_env_specs(env)
    td = env.reset()
    world = env.transform.world
    assert [a.name for a in world.agents] == ["pusher", "agent"] and world.agents[0].action_script is not None
    assert td["agents", "position"].shape == (4, 1, 2)  # the group's agent, not the pusher
    torch.testing.assert_close(td["agents", "position"][:, 0], world.agents[1].state.pos)
    assert td["agents", "contact"][:, 0, 0].tolist() == [True, False, True, False]
    torch.testing.assert_close(td["agents", "clearance"][:, 0, 0], torch.tensor([-0.05, 0.05, -0.01, 0.01]),
                               atol=1e-5, rtol=0)
    # every pair counted, the scripted one among them: world order, both ways
    assert clearance(world).shape == (4, 2) and bool((contacts(world)[:, 0] == contacts(world)[:, 1]).all())

    shielded = shapes_env(VmasShield(), agent_pos, pusher_pos=pusher_pos)
    with pytest.raises(ValueError, match=r"VmasShield: agents \['pusher'\] move by an action_script"):
        shielded.reset()


def test_state_runs_on_flocking_whose_target_is_scripted():
    env = TransformedEnv(VmasEnv("flocking", num_envs=4, seed=0), VmasState())
    world = env.transform.world
    scripted = [a.name for a in world.agents if a.action_script is not None]
    assert scripted == ["target"] and world.agents[0].collide  # a body the others can touch
    td = rollout(env, "random", 20)
    contact = td["next", "agents", "contact"]
    assert contact.shape == (4, 20, 4, 1) and contact.dtype == torch.bool
    assert bool(torch.isfinite(td["next", "agents", "clearance"]).all())
    torch.testing.assert_close(td["next", "agents", "position"][:, -1], world_state(world)["position"][:, 1:])


def test_the_count_refuses_box_agents_by_name():
    env = shapes_env(VmasState(), place("ghost", [(0.0, 2.0)] * 2), box_agent=True)
    with pytest.raises(ValueError, match=r"exact for Sphere agents only; agent \(Box\)"):
        env.reset()
