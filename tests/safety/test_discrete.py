"""Discrete-time rows: the braking segment, recursive feasibility, and "certified ⇒ safe" for the step as simulated."""

import itertools
import math

import pytest
import torch

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.envs.dynamics import integrate
from safe_torchrl.safety import HOCBFSafetyLayer, HOCBFSafetyTransform
from safe_torchrl.safety.discrete import ROUNDING_GUARD, StepModel, decay_from_pole, stopping_barriers
from safe_torchrl.testing.invariance import POLICIES

GRID = list(itertools.product((0.25, 2.0), (0.2, 1.0), (0.02, 0.005), (2, 3)))  # dt, pole, u_max, dim


def _brake(v, u_max, dt):
    """u_b = −a·v/‖v‖ with a = min(u_max, ‖v‖/dt): the action the segment gain is built for."""
    speed = v.norm(dim=-1, keepdim=True)
    a = torch.minimum(torch.full_like(speed, u_max), speed / dt)
    return -a * v / speed.clamp_min(1e-300)


def _safe_states(sc, n_scenes, seed, dtype=torch.float64):
    """Random states (positions, velocities up to v_max) inside the invariant set H ≥ 0, margin 0."""
    g = torch.Generator().manual_seed(seed)
    c = StepModel.zoh(sc.dt).segment_gain(sc.v_max, sc.u_max)
    shape = (4096, sc.n_drones, sc.dim)
    p = torch.rand(shape, generator=g, dtype=dtype) * sc.world_size
    direction = torch.randn(shape, generator=g, dtype=dtype)
    v = direction / direction.norm(dim=-1, keepdim=True) * torch.rand((*shape[:-1], 1), generator=g, dtype=dtype) * sc.v_max
    v = v * (torch.rand((shape[0], 1, 1), generator=g, dtype=dtype) < 0.8)  # some scenes at rest
    o = torch.rand((shape[0], sc.n_obstacles, sc.dim), generator=g, dtype=dtype) * sc.world_size
    R = torch.full((shape[0], sc.n_obstacles), sc.obstacle_radius, dtype=dtype)
    h_o, h_t = stopping_barriers(p, v, o, R, drone_radius=sc.drone_radius, margin=sc.barrier_margin * (1 + ROUNDING_GUARD),
                                 c=c)
    keep = (h_o.flatten(1).min(-1).values > 1e-3) & (h_t.flatten(1).min(-1).values > 1e-3)
    idx = keep.nonzero().squeeze(-1)[:n_scenes]
    assert len(idx) >= n_scenes // 2, "too few safe states drawn"
    return p[idx], v[idx], o[idx], R[idx]


def test_segment_gain_keeps_the_braking_segment_inside():
    """S(x⁺) ⊆ S(x) under the braking action, for every speed up to v_max (ZOH and a damped step)."""
    for step, v_max, u_max in [(StepModel.zoh(0.5), 0.1, 0.02), (StepModel.zoh(2.0), 0.1, 0.005),
                               (StepModel.zoh(0.1), 1.0, 50.0), (StepModel(0.09, 0.01, 0.9, 0.1), 1.0, 2.0)]:
        c = step.segment_gain(v_max, u_max)
        s = torch.linspace(0, v_max, 2001, dtype=torch.float64)
        a = torch.minimum(torch.full_like(s, u_max), step.beta_v * s / step.beta_u)
        start = step.alpha_v * s - step.alpha_u * a  # the next segment's start along v̂, from p
        end = start + c * (step.beta_v * s - step.beta_u * a)
        assert (start >= -1e-15).all() and (end <= c * s + 1e-15).all(), (step, v_max, u_max)
        # and c is the smallest such gain: 1 % less fails somewhere (where it is not the dt/2 floor)
        if c > step.alpha_v - step.alpha_u * step.beta_v / step.beta_u + 1e-9:
            assert (start + 0.99 * c * (step.beta_v * s - step.beta_u * a) > 0.99 * c * s + 1e-15).any()


def test_decay_maps_a_pole_into_zero_one():
    assert decay_from_pole(0.4, 0.5) == pytest.approx(1 - math.exp(-0.2))
    assert 0 < decay_from_pole(1e-9, 0.01) < decay_from_pole(10.0, 10.0) <= 1


@pytest.mark.parametrize("dt, pole, u_max, dim", GRID)
def test_braking_meets_every_row_from_the_invariant_set(dt, pole, u_max, dim):
    """Recursive feasibility: wherever every H ≥ 0, braking satisfies every row with ε = 0."""
    sc = DroneScenario(n_drones=4, n_obstacles=3, dim=dim, world_size=4.0, dt=dt, u_max=u_max, barrier_margin=0.0)
    layer = HOCBFSafetyLayer.from_scenario(sc, poles=(pole, pole))
    p, v, o, R = _safe_states(sc, 256, seed=1)
    G, h = layer.rows(p, v, o, R)
    z = torch.cat([_brake(v, u_max, dt), torch.zeros_like(v[..., :1])], dim=-1)
    assert ((G @ z.unsqueeze(-1)).squeeze(-1) - h).max() <= 1e-12


@pytest.mark.parametrize("dt, pole, u_max, dim", GRID)
def test_certified_action_is_safe_at_the_next_sample(dt, pole, u_max, dim):
    """From the invariant set, any nominal (random or pushing in), the certified action stepped as the env
    does (ZOH then the speed clamp) keeps H ≥ 0 and every centre distance at least the contact distance."""
    sc = DroneScenario(n_drones=4, n_obstacles=3, dim=dim, world_size=4.0, dt=dt, u_max=u_max, barrier_margin=0.0)
    layer = HOCBFSafetyLayer.from_scenario(sc, poles=(pole, pole), escape_distance=None, differentiable=False)
    p, v, o, R = _safe_states(sc, 256, seed=2)
    g = torch.Generator().manual_seed(3)
    towards = (o[:, :1] - p) / (o[:, :1] - p).norm(dim=-1, keepdim=True)
    for nominal in (torch.randn(p.shape, generator=g, dtype=p.dtype) * 3 * u_max, 5 * u_max * towards,
                    5 * u_max * v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)):
        out = layer.project(nominal, p, v, o, R)
        assert (out["slack"] == 0).all() and out["qp_ok"].all()
        p1, v1 = integrate(p, v, out["action"], dt, sc.v_max)
        h_o, h_t = stopping_barriers(p1, v1, o, R, drone_radius=sc.drone_radius, margin=0.0,
                                     c=layer.step_model.segment_gain(sc.v_max, sc.u_max))
        assert h_o.min() >= 0 and h_t.min() >= 0
        team = (p1.unsqueeze(-2) - p1.unsqueeze(-3)).norm(dim=-1) + torch.eye(sc.n_drones, dtype=p.dtype)
        assert team.min() >= 2 * sc.drone_radius
        assert ((p1.unsqueeze(-2) - o.unsqueeze(-3)).norm(dim=-1) >= sc.obstacle_contact_distance).all()


def test_pair_rows_agree():
    """Both drones of a pair take the same normal with opposite signs and split one margin."""
    sc = DroneScenario(n_drones=2, n_obstacles=0, dt=1.0, barrier_margin=0.0)
    layer = HOCBFSafetyLayer.from_scenario(sc)
    p = torch.tensor([[[0.0, 0.0], [1.0, 0.3]]], dtype=torch.float64)
    v = torch.tensor([[[0.08, 0.0], [-0.05, -0.02]]], dtype=torch.float64)
    G, h = layer.rows(p, v, torch.zeros(1, 0, 2, dtype=torch.float64), torch.zeros(1, 0, dtype=torch.float64))
    assert torch.allclose(G[0, 0, 0, :2], -G[0, 1, 0, :2], atol=0, rtol=0)


@pytest.mark.parametrize("dt, pole, u_max, dim", [(2.0, 1.0, 0.005, 2), (0.25, 0.2, 0.02, 3), (1.0, 0.4, 0.02, 2)])
@pytest.mark.parametrize("policy", sorted(POLICIES))
def test_rollout_margin_zero_no_contact_and_never_healthy_in_contact(dt, pole, u_max, dim, policy):
    """The env as written, margin 0, 8 drones and 6 obstacles: 0 contact-steps, and no slack from safe starts."""
    sc = DroneScenario(n_drones=8, n_obstacles=6, world_size=3.0, dim=dim, dt=dt, u_max=u_max, barrier_margin=0.0,
                       max_steps=60, observation="paper")
    env = MultiDroneEnv(sc, num_envs=6, seed=5).append_transform(
        HOCBFSafetyTransform.from_scenario(sc, poles=(pole, pole), escape_distance=None, differentiable=False))
    with torch.no_grad():
        td = env.rollout(60, POLICIES[policy](sc))
    info, shield = td["next", "agents", "info"], td["next", "agents", "shield"]
    contact = info["collision_team"] | info["collision_obstacle"]
    assert int(contact.sum()) == 0
    assert (shield["slack"] == 0).all() and shield["qp_ok"].all()


def test_unsafe_start_is_reported_not_hidden():
    """Drones that start inside each other: the rows ask to recover, and where that needs slack it reads > 0."""
    sc = DroneScenario(n_drones=2, n_obstacles=0, dt=0.5, barrier_margin=0.0)
    layer = HOCBFSafetyLayer.from_scenario(sc, escape_distance=None)
    p = torch.tensor([[[1.0, 1.0], [1.05, 1.0]]], dtype=torch.float64)
    v = torch.tensor([[[0.1, 0.0], [-0.1, 0.0]]], dtype=torch.float64)
    out = layer.project(torch.zeros_like(p), p, v, torch.zeros(1, 0, 2, dtype=torch.float64),
                        torch.zeros(1, 0, dtype=torch.float64))
    assert (out["slack"] > 0).all()


def test_discrete_rows_need_the_period():
    with pytest.raises(ValueError, match="rows='discrete' needs the control period"):
        HOCBFSafetyLayer(drone_radius=0.1, margin=0.0, u_max=0.02, v_max=0.1)
    layer = HOCBFSafetyLayer(drone_radius=0.1, margin=0.0, u_max=0.02, v_max=0.1, rows="continuous")
    assert layer.step_model is None
    with pytest.raises(ValueError, match="rows must be one of"):
        HOCBFSafetyLayer(drone_radius=0.1, margin=0.0, u_max=0.02, v_max=0.1, rows="sampled", dt=0.5)


def test_continuous_rows_refuse_a_margin_below_what_a_head_on_approach_needs():
    sc = DroneScenario(barrier_margin=0.0)
    HOCBFSafetyLayer.from_scenario(sc, rows="continuous")  # poles 0.4 at dt 0.5 s: a head-on approach needs none
    with pytest.raises(ValueError, match=r"margin must be >= 0\.0825\d* for rows='continuous' at dt=0\.5"):
        HOCBFSafetyLayer.from_scenario(sc, rows="continuous", poles=(1.0, 1.0))
    with pytest.raises(ValueError, match="whatever the margin"):
        HOCBFSafetyLayer.from_scenario(sc.replace(dt=2.0), rows="continuous", poles=(1.0, 1.0))


def _head_on_closest(layer, radius, dt=0.5, v_max=0.1, phases=64):
    """Smallest centre distance of full thrust at an obstacle from full speed, over starts spread across one step."""
    start = torch.linspace(0, v_max * dt, phases + 1, dtype=torch.float64)[:-1]
    p = torch.stack([start, torch.zeros_like(start)], -1).unsqueeze(-2)  # [phases, 1, 2]
    v = torch.tensor([v_max, 0.0], dtype=torch.float64).expand_as(p).clone()
    o = torch.tensor([2.0, 0.0], dtype=torch.float64).expand_as(p).clone()
    R = torch.full((phases, 1), radius, dtype=torch.float64)
    push = torch.tensor([1.0, 0.0], dtype=torch.float64).expand_as(p)
    closest = math.inf
    for _ in range(200):
        p, v = integrate(p, v, layer.project(push, p, v, o, R)["action"], dt, v_max)
        closest = min(closest, float((p - o).norm(dim=-1).min()))
    return closest


@pytest.mark.parametrize("radius", [0.0, 0.2])
def test_the_continuous_margin_it_asks_for_keeps_a_head_on_approach_apart(radius):
    """At the margin the check computes (poles 1, dt 0.5 s), full thrust at an obstacle from full speed does not
    touch, from any sampling phase."""
    from safe_torchrl.safety.barriers import continuous_margin_needed

    need = continuous_margin_needed(0.1, dt=0.5, v_max=0.1, u_max=0.02, k1=1.0, k2=2.0)
    sc = DroneScenario(n_drones=1, n_obstacles=1, barrier_margin=need, dt=0.5)
    layer = HOCBFSafetyLayer.from_scenario(sc, rows="continuous", poles=(1.0, 1.0), escape_distance=None)
    assert _head_on_closest(layer, radius) >= sc.drone_radius + radius


@pytest.mark.parametrize("dim", [2, 3])
def test_walls_keep_the_drones_inside_from_any_push(dim):
    """bounds: drones pushed at full thrust at the walls (and at each other) stop inside, without slack."""
    sc = DroneScenario(n_drones=4, n_obstacles=0, dim=dim, dt=1.0, barrier_margin=0.0)
    walls = tuple((0.0, 2.0) for _ in range(dim))
    layer = HOCBFSafetyLayer.from_scenario(sc, bounds=walls, escape_distance=None)
    g = torch.Generator().manual_seed(0)
    corners = torch.tensor([[0, 0, 0], [1, 0, 1], [0, 1, 1], [1, 1, 0]], dtype=torch.float64)[:, :dim]
    p = 0.6 + 0.8 * corners + 0.1 * torch.rand(32, 4, dim, generator=g, dtype=torch.float64)  # apart, inside
    v = torch.zeros_like(p)
    push = torch.randn(32, 4, dim, generator=g, dtype=torch.float64).sign() * sc.u_max * 5
    o, R = torch.zeros(32, 0, dim, dtype=torch.float64), torch.zeros(32, 0, dtype=torch.float64)
    for _ in range(120):
        out = layer.project(push, p, v, o, R)
        assert (out["slack"] == 0).all()
        p, v = integrate(p, v, out["action"], sc.dt, sc.v_max)
        assert bool(((p >= 0) & (p <= 2)).all())
    assert float(p.max()) > 1.99 and float(p.min()) < 0.01  # they did reach the walls


@pytest.mark.parametrize("bounds", [((0, 2),), ((0, 2), (1, 1)), ((0, 2), (0, float("nan"))), "ab", ((0, 1, 2), None)])
def test_bad_bounds_are_refused(bounds):
    with pytest.raises(ValueError, match="HOCBFSafetyLayer: bounds must be"):
        HOCBFSafetyLayer.from_scenario(DroneScenario(), bounds=bounds)


def test_bounds_need_the_discrete_rows():
    with pytest.raises(ValueError, match="bounds are rows of the discrete-time barrier"):
        HOCBFSafetyLayer.from_scenario(DroneScenario(), rows="continuous", bounds=((0, 2), (0, 2)))


def test_a_row_bound_is_a_floor_never_a_reason_to_drop_a_body_that_could_matter():
    """With max_neighbours/max_obstacles/sensing_radius, the discrete rows keep every body whose barrier
    is within one period's motion (it could reach contact by the next sample), however many that is,
    and the 8 drones of a crowd pushed at its centre with max_neighbours=1 never touch."""
    sc = DroneScenario(n_drones=8, n_obstacles=6, world_size=3.0, barrier_margin=0.0, max_steps=80,
                       observation="paper")
    kw = dict(max_neighbours=1, max_obstacles=1, sensing_radius=0.01, escape_distance=None, differentiable=False)
    env = MultiDroneEnv(sc, num_envs=8, seed=2).append_transform(HOCBFSafetyTransform.from_scenario(sc, **kw))
    with torch.no_grad():
        td = env.rollout(80, POLICIES["swarm_centre"](sc))
    info, shield = td["next", "agents", "info"], td["next", "agents", "shield"]
    assert int((info["collision_team"] | info["collision_obstacle"]).sum()) == 0
    assert (shield["slack"] == 0).all()
    # and the rows of a crowded state hold more than the floor of one teammate
    layer = HOCBFSafetyLayer.from_scenario(sc, **kw)
    p, v = td["agents", "position"][:, -1].double(), td["agents", "velocity"][:, -1].double()
    o, R = td["obstacles", "position"][:, -1].double(), td["obstacles", "radius"][:, -1].double()
    G, _ = layer.rows(p, v, o, R)
    assert G.shape[-2] > 1 + 1 + 1 + 4


@pytest.mark.parametrize("world, dim", [(2.0, 2), (35.0, 2), (700.0, 2), (700.0, 3)])
def test_the_rounding_bound_covers_a_float32_step_at_any_coordinates(world, dim):
    """|simulated − exact| of both ends of the next stopping segment ≤ rounding_bound, from float32 states."""
    from safe_torchrl.envs import dynamics
    from safe_torchrl.safety.discrete import rounding_bound

    g = torch.Generator().manual_seed(int(world) + dim)
    dt, v_max, u_max, shape = 0.5, 0.1, 0.02, (4096, 4, dim)
    p = (torch.rand(shape, generator=g, dtype=torch.float64) * world).float()
    v = torch.randn(shape, generator=g)
    v = v / v.norm(dim=-1, keepdim=True) * torch.rand((*shape[:-1], 1), generator=g) * v_max * 1.05  # some clamped
    u = (torch.rand(shape, generator=g) * 2 - 1) * u_max
    step = StepModel.zoh(dt)
    c = step.segment_gain(v_max, u_max)
    motion = step.alpha_v * v_max + step.alpha_u * math.sqrt(dim) * u_max + c * step.beta_u * math.sqrt(dim) * u_max
    p32, v32 = dynamics.integrate(p, v, u, dt, v_max)  # the simulator as written
    p64, v64 = dynamics.integrate(p.double(), v.double(), u.double(), dt, v_max)  # the step the rows predict
    bound = rounding_bound(p.double(), c * v.double(), state_eps=torch.finfo(torch.float32).eps, motion=motion, c=c,
                           v_max=v_max, updates=1)
    near = (p32.double() - p64).norm(dim=-1)
    far = (p32.double() + c * v32.double() - (p64 + c * v64)).norm(dim=-1)
    assert (near <= bound).all() and (far <= bound).all()
    assert float(torch.maximum(near, far).max() / bound.max()) > 0.05  # a bound of the right size, not a huge one


def test_margin_zero_in_a_large_world_makes_no_contact_where_a_guard_relative_to_delta_did(monkeypatch):
    """35 km world, 1 m drones, full thrust at the nearest obstacle, margin 0: float32 rounding at
    the coordinates (~4 mm) exceeds 1e-4·δ (0.2 mm); a guard without the rounding term touches."""
    from safe_torchrl.envs import MultiDroneEnv
    from safe_torchrl.safety import HOCBFSafetyTransform, discrete
    from safe_torchrl.testing.invariance import at_nearest_obstacle

    sc = DroneScenario(n_drones=9, n_obstacles=4, world_size=35.581452900924006, drone_radius=0.0010845718173519117,
                       obstacle_radius=0.02398763938181558, barrier_margin=0.0, dt=0.5, v_max=0.2490219004464373,
                       u_max=0.15038054340799933, max_steps=150, target_tolerance=0.001, observation="paper")

    def contacts_and_slack():
        env = MultiDroneEnv(sc, num_envs=8, seed=33).append_transform(
            HOCBFSafetyTransform.from_scenario(sc, poles=(0.4, 0.4), escape_distance=None, differentiable=False))
        with torch.no_grad():
            td = env.rollout(sc.max_steps, at_nearest_obstacle(sc))
        info = td["next", "agents", "info"]
        return int((info["collision_team"] | info["collision_obstacle"]).sum()), int((td["next", "agents", "shield",
                                                                                          "slack"] > 0).sum())

    assert contacts_and_slack() == (0, 0)
    monkeypatch.setattr(discrete, "rounding_bound", lambda position, *a, **k: position.new_zeros(position.shape[:-1]))
    assert contacts_and_slack()[0] > 0  # the scene is one where rounding matters


@pytest.mark.parametrize("dt", [1e-300, 1e300])
def test_a_period_whose_step_overflows_or_vanishes_is_refused_naming_dt(dt):
    with pytest.raises(ValueError, match=r"dt=.*out of range"):
        StepModel.zoh(dt)


@pytest.mark.parametrize("sensing_radius, mixed", [(None, False), (0.4, True)])
def test_a_swarms_rows_are_the_same_with_the_pairs_narrowed_first(sensing_radius, mixed):
    """Beyond PREFILTER_FACTOR × the row floor, the exact terms are computed only for the bodies the selection can keep
    (discrete._candidates, from distance bounds): the rows must equal, bit for bit, those computed over every body."""
    from safe_torchrl.safety import discrete
    g = torch.Generator().manual_seed(8)
    n, m, B = 48, 40, 3
    sc = DroneScenario(n_drones=n, n_obstacles=m, world_size=6.0, obstacle_radius=0.1, observation="paper")
    radius = (0.02 + 0.06 * torch.rand(n, generator=g, dtype=torch.float64)) if mixed else sc.drone_radius
    layer = HOCBFSafetyLayer.from_scenario(sc, sensing_radius=sensing_radius, drone_radius=radius)
    p = 6.0 * torch.rand(B, n, 2, generator=g, dtype=torch.float64)
    v = sc.v_max * (2 * torch.rand(B, n, 2, generator=g, dtype=torch.float64) - 1) / 1.5
    o = 6.0 * torch.rand(B, m, 2, generator=g, dtype=torch.float64)
    R = 0.05 + 0.1 * torch.rand(B, m, generator=g, dtype=torch.float64)
    assert n - 1 > discrete.PREFILTER_FACTOR * 8 and m > discrete.PREFILTER_FACTOR * 8  # both narrowed
    G1, h1 = layer.rows(p, v, o, R)
    default = discrete.PREFILTER_FACTOR
    discrete.PREFILTER_FACTOR = 10**9  # every body's exact terms
    try:
        G0, h0 = layer.rows(p, v, o, R)
    finally:
        discrete.PREFILTER_FACTOR = default
    assert torch.equal(G0, G1) and torch.equal(h0, h1)
