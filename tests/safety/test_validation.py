"""Bad options are refused at construction, naming the argument, its rule and its value.

Every option of the shield that would otherwise be accepted and silently weaken it (drop barrier
rows, take complex poles, shrink a safety distance) raises a ``ValueError``; so do bad inputs at
call time. A nominal action far outside the box gives the answer of its clip into the box, slack
included; a nominal inside it is projected as before.
"""

import itertools
import math

import pytest
import torch

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.safety import HOCBFSafetyLayer, HOCBFSafetyTransform, hocbf_rows
from safe_torchrl.safety.barriers import gains_from_poles, row_count

pytestmark = pytest.mark.usefixtures("one_thread")

SC = DroneScenario()
NAN, INF = float("nan"), float("inf")

# (argument, bad value): the scene's numbers, gains, row bounds, modes, keys
LAYER_BAD = [
    *[("drone_radius", v) for v in (0, 0.0, -0.1, NAN, INF, True, "0.1", None)],
    *[("margin", v) for v in (-0.01, NAN, INF, -INF, False, "0")],
    *[("u_max", v) for v in (0, -0.02, NAN, INF, True)],
    *[("v_max", v) for v in (0.0, -1, NAN, INF)],
    *[("poles", v) for v in ((0.4,), (0.4, 0.4, 0.4), (0.4, -0.4), (0.0, 0.4), (NAN, 0.4), (0.4, INF),
                             (True, 0.4), "ab", 0.4, None)],
    *[("k_v", v) for v in (0, -1.0, NAN, INF)],
    *[("slack_weight", v) for v in (0, -1e6, NAN, INF)],
    *[("max_neighbours", v) for v in (0, -1, 1.5, 2.0, True, "2")],
    *[("max_obstacles", v) for v in (0, -3, 1.0, False)],
    *[("sensing_radius", v) for v in (-1, 0, 0.0, -0.5, NAN, INF, True, "1")],
    *[("escape_distance", v) for v in (0, 0.0, -0.1, NAN, INF)],
    *[("dt", v) for v in (0, -0.5, NAN, INF, True, "0.5")],
    ("rows", "sampled"), ("rows", None), ("step_model", 0.5),
    ("backend", "osqp"), ("backend", None),
    ("slack_mode", "hard"), ("slack_mode", 1),
    ("team_mode", "paper"), ("team_mode", None),
    ("differentiable", "no"), ("differentiable", 1),
    ("solver_dtype", torch.float16), ("solver_dtype", "float64"),
    ("action_key", ["agents", "nominal_action"]), ("out_action_key", ""), ("position_key", ("agents", 1)),
    ("velocity_key", ()), ("obstacle_position_key", None), ("obstacle_radius_key", ("obstacles", "")),
    ("diagnostics_key", 3),
]


def _message(excinfo) -> str:
    return str(excinfo.value)


@pytest.mark.parametrize("name, value", LAYER_BAD, ids=[f"{n}={v!r}" for n, v in LAYER_BAD])
def test_layer_refuses_each_bad_argument_naming_it_and_its_value(name, value):
    with pytest.raises(ValueError) as excinfo:
        HOCBFSafetyLayer.from_scenario(SC, **{name: value})
    message = _message(excinfo)
    assert message.startswith(f"HOCBFSafetyLayer: {name} must be ")
    assert message.endswith(f"got {value!r}")


# (k1, k2, the argument named): with team_mode="reciprocal" (the mode that takes gains)
GAINS_BAD = [
    (1.0, 0.5, "k1, k2"),  # k2² = 0.25 < 4·k1 = 4: complex poles
    (0.16, 0.79, "k1, k2"),  # just underdamped (0.8 gives the double pole 0.4)
    (0.0, 0.8, "k1"), (-0.16, 0.8, "k1"), (NAN, 0.8, "k1"), (True, 0.8, "k1"),
    (0.16, 0.0, "k2"), (0.16, -0.8, "k2"), (0.16, INF, "k2"),
]


@pytest.mark.parametrize("k1, k2, name", GAINS_BAD)
def test_gains_must_be_positive_with_real_poles(k1, k2, name):
    with pytest.raises(ValueError) as excinfo:
        HOCBFSafetyLayer.from_scenario(SC, team_mode="reciprocal", k1=k1, k2=k2)
    message = _message(excinfo)
    assert message.startswith(f"HOCBFSafetyLayer: {name} must ")
    if name == "k1, k2":
        assert "real poles" in message and f"got k1={k1!r}, k2={k2!r}" in message
    else:
        assert message.endswith(f"got {k1 if name == 'k1' else k2!r}")


def test_gains_pairing_and_mode():
    with pytest.raises(ValueError, match="HOCBFSafetyLayer: give both k1 and k2.*k1=1.0, k2=None"):
        HOCBFSafetyLayer.from_scenario(SC, k1=1.0)
    with pytest.raises(ValueError, match="team_mode='velocity' is parameterised by poles"):
        HOCBFSafetyLayer.from_scenario(SC, k1=0.04, k2=0.4)


def test_the_edges_of_each_rule_are_accepted():
    # real, equal poles (k2² = 4·k1 exactly, or up to round-off), margin 0, one neighbour/obstacle,
    # a small sensing radius, ints for floats, and the defaults' Nones
    for p in (0.4, 0.3, 0.1, 1.7, 1e-3):
        HOCBFSafetyLayer.from_scenario(SC, team_mode="reciprocal", k1=p * p, k2=2 * p)
    HOCBFSafetyLayer.from_scenario(SC, team_mode="reciprocal", k1=0.04, k2=0.4)
    layer = HOCBFSafetyLayer(drone_radius=1, margin=0, u_max=1, v_max=2, dt=1, poles=[1, 2], k_v=1, slack_weight=10,
                             max_neighbours=1, max_obstacles=1, sensing_radius=1e-3, escape_distance=None)
    assert layer.row_kwargs["team_poles"] == (1.0, 2.0) and layer.row_kwargs["max_neighbours"] == 1
    assert all(isinstance(layer.row_kwargs[k], float) for k in ("drone_radius", "margin", "u_max", "sensing_radius"))
    HOCBFSafetyLayer.from_scenario(SC, solver_dtype=torch.float32, action_key="u", diagnostics_key=("a", "b", "c"))


# ---------------------------------------------------------------------------------------------- hocbf_rows
ROWS_KW = dict(drone_radius=0.1, margin=0.05, u_max=0.02, v_max=0.1, k1=0.04, k2=0.4, k_v=1.0, team_mode="reciprocal")
ROWS_BAD = [
    *[("sensing_radius", v) for v in (-1, 0, NAN, INF)],
    *[("max_neighbours", v) for v in (0, -1, 1.5, True)],
    *[("max_obstacles", v) for v in (0, -1, 2.0)],
    *[("k1", v) for v in (0, -0.04, NAN, INF)],
    *[("k2", v) for v in (0, -0.4, NAN)],
    *[("k_v", v) for v in (0, -1.0, INF)],
    *[("drone_radius", v) for v in (0, -0.1, NAN)],
    *[("margin", v) for v in (-0.05, INF)],
    *[("u_max", v) for v in (0, NAN)],
    *[("v_max", v) for v in (-0.1, INF)],
    ("team_mode", "paper"),
    ("n_rows", 12.0),
]


@pytest.mark.parametrize("name, value", ROWS_BAD, ids=[f"{n}={v!r}" for n, v in ROWS_BAD])
def test_hocbf_rows_refuses_bad_options_when_called_directly(name, value):
    p, v = torch.rand(2, 3, 2), torch.zeros(2, 3, 2)
    o, R = torch.rand(2, 2, 2), torch.full((2, 2), 0.2)
    with pytest.raises(ValueError) as excinfo:
        hocbf_rows(p, v, o, R, **{**ROWS_KW, name: value})
    message = _message(excinfo)
    assert message.startswith(f"hocbf_rows: {name} must be ") and message.endswith(f"got {value!r}")


def test_hocbf_rows_refuses_complex_poles_and_bad_team_poles():
    p, v, o, R = torch.rand(3, 2), torch.zeros(3, 2), torch.rand(1, 2), torch.full((1,), 0.2)
    with pytest.raises(ValueError, match=r"hocbf_rows: k1, k2 must give real poles .*k1=1.0, k2=0.5"):
        hocbf_rows(p, v, o, R, **{**ROWS_KW, "k1": 1.0, "k2": 0.5})
    for bad in [(0.4, -0.4), (0.4,), (NAN, 0.4)]:
        with pytest.raises(ValueError, match=r"hocbf_rows: poles must be two finite numbers > 0"):
            hocbf_rows(p, v, o, R, **{**ROWS_KW, "team_mode": "velocity", "team_poles": bad})


@pytest.mark.parametrize("poles", [(NAN, 0.4), (INF, 0.4), (0.4, -1.0), (0.0, 0.4)])
def test_gains_from_poles_refuses_non_finite_or_non_positive_poles(poles):
    with pytest.raises(ValueError, match="poles must be finite and positive"):
        gains_from_poles(*poles)


# ---------------------------------------------------------------------------------------------- call time
def _scene(dim=2, batch=64, seed=0, n_drones=4, n_obstacles=3, speed=0.9):
    sc = DroneScenario(dim=dim, n_drones=n_drones, n_obstacles=n_obstacles)
    td = MultiDroneEnv(sc, num_envs=batch, seed=seed).reset()
    g = torch.Generator().manual_seed(seed)
    velocity = (torch.rand(td["agents", "velocity"].shape, generator=g) * 2 - 1) * sc.v_max * speed
    return sc, [td["agents", "position"], velocity, td["obstacles", "position"], td["obstacles", "radius"]]


def test_a_negative_obstacle_radius_is_refused_at_call_time():
    sc, (p, v, o, R) = _scene()
    layer = HOCBFSafetyLayer.from_scenario(sc)
    R = R.clone()
    R[3, 1] = -0.2
    with pytest.raises(ValueError, match=r"obstacle radius .* must be >= 0, got -0.2 \(its smallest entry\)"):
        layer.project(torch.zeros_like(p), p, v, o, R)
    R[3, 1] = 0.0  # a point obstacle is an obstacle
    layer.project(torch.zeros_like(p), p, v, o, R)


@pytest.mark.parametrize("d", [1, 4])
def test_the_action_dimension_must_be_2_or_3(d):
    layer = HOCBFSafetyLayer.from_scenario(SC, escape_distance=None)  # (the escape has its own check)
    x = torch.rand(2, 3, d)
    with pytest.raises(ValueError, match=f"d must be 2 or 3, got d={d}"):
        layer.project(x, x, torch.zeros_like(x), torch.rand(2, 1, d), torch.full((2, 1), 0.2))


@pytest.mark.parametrize("which", [0, 1, 2, 3])
@pytest.mark.parametrize("bad", [NAN, INF])
def test_a_non_finite_state_is_refused(which, bad):
    sc, state = _scene(batch=4)
    state = [s.clone() for s in state]
    state[which].view(-1)[0] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        HOCBFSafetyLayer.from_scenario(sc).project(torch.zeros_like(state[0]), *state)


# ---------------------------------------------------------------------------------------------- the box clip
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("options", [{}, dict(slack_mode="soft"), dict(escape_distance=None),
                                     dict(team_mode="reciprocal")], ids=["default", "soft", "no-escape", "reciprocal"])
def test_a_huge_nominal_gives_its_clip_s_answer_slack_included(dim, options, dtype):
    sc, state = _scene(dim=dim, seed=dim)
    state = [s.to(dtype) for s in state]
    layer = HOCBFSafetyLayer.from_scenario(sc, **options)
    g = torch.Generator().manual_seed(7)
    unit = torch.nn.functional.normalize(torch.randn(state[0].shape, generator=g, dtype=dtype), dim=-1)
    clipped = layer.project((unit * 1e15).clamp(-sc.u_max, sc.u_max), *state)
    assert bool((clipped["slack"] > 0).any()), "the check needs states where no safe action exists"
    for scale in (1e6, 1e15):
        nominal = unit * scale
        out = layer.project(nominal, *state)
        if dtype == torch.float64:  # the same clip, bit for bit
            for name in ("action", "slack", "active_rows", "qp_ok"):
                assert torch.equal(out[name], clipped[name]), name
        else:  # float32 holds u_max = 0.02 only to its round-off; the layer clips in float64
            torch.testing.assert_close(out["action"], clipped["action"])
            torch.testing.assert_close(out["slack"], clipped["slack"])
        # intervention is still measured from the nominal as given
        torch.testing.assert_close(out["intervention"], (out["action"] - nominal).norm(dim=-1, keepdim=True))
    # and every row holds with the reported slack, the action inside the box
    G, h = layer.rows(*[s.double() for s in state])
    u, slack = out["action"].double(), out["slack"].double()
    assert bool((u.abs() <= sc.u_max * (1 + 1e-6)).all())
    assert bool(((G[..., :-1] * u.unsqueeze(-2)).sum(-1) + G[..., -1] * slack <= h + 1e-6).all())


@pytest.mark.parametrize("dim", [2, 3])
def test_a_nominal_inside_the_box_is_not_touched_by_the_clip(dim):
    # far from everything and at rest no row binds: the safe action is the nominal, bit for bit,
    # on the box's faces and corners too, and its Jacobian is the identity (the clip passes gradient
    # on the box's boundary)
    u_max = SC.u_max
    corners = torch.tensor(list(itertools.product((-u_max, 0.0, u_max, 0.5 * u_max), repeat=dim)))
    nominal = corners.unsqueeze(-2).to(torch.float64).requires_grad_()  # [B, 1, d]: one drone
    p = torch.ones_like(nominal.detach())
    o, R = torch.full((nominal.shape[0], 1, dim), 5.0, dtype=torch.float64), torch.full((nominal.shape[0], 1), 0.2,
                                                                                         dtype=torch.float64)
    layer = HOCBFSafetyLayer.from_scenario(SC)
    out = layer.project(nominal, p, torch.zeros_like(p), o, R)
    assert torch.equal(out["action"].detach(), nominal.detach())
    assert bool((out["slack"] == 0).all()) and bool((out["intervention"] == 0).all())
    for k in range(dim):
        (grad,) = torch.autograd.grad(out["action"][..., k].sum(), nominal, retain_graph=True)
        assert torch.equal(grad, torch.nn.functional.one_hot(torch.tensor(k), dim).to(grad).expand_as(grad))


# ---------------------------------------------------------------------------------------------- no row dropped silently
GRID = list(itertools.product([None, -1.0, 0.0, 0.3, 5.0],  # sensing_radius
                              [None, 0, 1, 2],  # max_neighbours
                              [None, 0, 1, 2]))  # max_obstacles


@pytest.mark.parametrize("dim", [2, 3])
def test_a_validated_layer_never_drops_a_barrier_row_silently(dim):
    """Over a grid of the row bounds, either the layer refuses the setting, or (the continuous-time
    rows) it keeps a live row for every teammate and obstacle among the nearest ones whose surface is
    within the sensing radius (all of them without bounds), and :func:`row_count` rows in all. (The
    discrete-time rows keep more where a body could matter: tests/safety/test_discrete.py.)"""
    sc, (p, v, o, R) = _scene(dim=dim, batch=16, n_drones=4, n_obstacles=3)
    n, m = p.shape[-2], o.shape[-2]
    refused = 0
    for sensing, neighbours, obstacles in GRID:
        options = dict(sensing_radius=sensing, max_neighbours=neighbours, max_obstacles=obstacles)
        bad = (sensing is not None and sensing <= 0) or neighbours == 0 or obstacles == 0
        if bad:
            with pytest.raises(ValueError, match="HOCBFSafetyLayer: (sensing_radius|max_neighbours|max_obstacles)"):
                HOCBFSafetyLayer.from_scenario(sc, **options)
            refused += 1
            continue
        layer = HOCBFSafetyLayer.from_scenario(sc, rows="continuous", **options)
        G, _ = layer.rows(p, v, o, R)
        k_o, k_t = min(obstacles or m, m), min(neighbours or n - 1, n - 1)
        assert G.shape[-2] == row_count(k_o, k_t, dim)
        live = (G[..., :k_o + k_t, :] != 0).any(-1)  # [B, N, k_o + k_t]
        # what should be live: the nearest k within the sensing radius (surface distance)
        reach = math.inf if sensing is None else sensing
        gap_o = (torch.cdist(p, o) - (sc.drone_radius + sc.barrier_margin + R.unsqueeze(-2))).sort(-1).values
        gap_t = torch.cdist(p, p) - sc.team_safety_distance
        gap_t = gap_t.masked_fill(torch.eye(n, dtype=torch.bool), math.inf).sort(-1).values[..., :n - 1]
        assert torch.equal(live[..., :k_o].sum(-1), (gap_o[..., :k_o] <= reach).sum(-1))
        assert torch.equal(live[..., k_o:].sum(-1), (gap_t[..., :k_t] <= reach).sum(-1))
        if sensing is None or sensing >= sc.world_diagonal:
            assert bool(live.all()), "without a sensing bound every kept row is live"
    assert refused == len(GRID) - 3 * 3 * 3


# ---------------------------------------------------------------------------------------------- the transform
def test_transform_validates_its_own_arguments():
    layer = HOCBFSafetyLayer.from_scenario(SC)
    with pytest.raises(TypeError, match="HOCBFSafetyTransform: layer must be an HOCBFSafetyLayer.*got dict"):
        HOCBFSafetyTransform({"drone_radius": 0.1})
    for name, key in [("action_key", ["agents", "action"]), ("safe_action_key", ""), ("safe_action_key", ("a", 2))]:
        with pytest.raises(ValueError) as excinfo:
            HOCBFSafetyTransform(layer, **{name: key})
        assert _message(excinfo).startswith(f"HOCBFSafetyTransform: {name} must be ")
        assert _message(excinfo).endswith(f"got {key!r}")
    for key in [("agents", "action"), ("agents", "position"), ("agents", "shield", "slack")]:
        with pytest.raises(ValueError, match=r"HOCBFSafetyTransform: safe_action_key must differ from"):
            HOCBFSafetyTransform(layer, safe_action_key=key)
    # the rest is the layer's
    with pytest.raises(ValueError, match=r"HOCBFSafetyLayer: sensing_radius must be None or a finite number > 0, got -1"):
        HOCBFSafetyTransform.from_scenario(SC, sensing_radius=-1)
    t = HOCBFSafetyTransform(layer, action_key="u", safe_action_key=("agents", "executed"))
    assert t.action_key == "u" and t.safe_action_key == ("agents", "executed")
