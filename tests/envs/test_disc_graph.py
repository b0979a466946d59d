"""The graph route (safe_torchrl.envs.disc_graph, route_direction(planner="graph")): a shortest way round discs."""

import math

import pytest
import torch

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.envs.disc_graph import GRAPH_SIDES, shortest_way
from safe_torchrl.envs.frames import heading_frame, to_frame
from safe_torchrl.envs.route import route_direction
from safe_torchrl.safety import native

COS = math.cos(math.pi / GRAPH_SIDES)


def _trace(p, t, obstacles, radius, planner="graph", h=0.02, steps=400):
    """Fly a point along the route with steps of h (the last one onto the target), pushed back onto a disc's
    circle where a step ends inside it, as the shield keeps a drone out of its safety distances:
    (arrived [B], length [B], the closest a step's straight line came to each disc centre [B, K])."""
    q = p.clone()
    length = torch.zeros(p.shape[0], dtype=p.dtype)
    closest = (obstacles - q.unsqueeze(-2)).norm(dim=-1)
    for _ in range(steps):
        way = route_direction(q.unsqueeze(-2), t.unsqueeze(-2), obstacles, radius, planner=planner).squeeze(-2)
        move = (t - q).norm(dim=-1).clamp(max=h)
        step = q + move.unsqueeze(-1) * way
        closest = torch.minimum(closest, (obstacles - step.unsqueeze(-2)).norm(dim=-1))
        out = step.unsqueeze(-2) - obstacles
        gap = out.norm(dim=-1, keepdim=True)
        inside = gap < radius
        pushed = torch.where(inside, obstacles + out / gap.clamp_min(1e-12) * radius, step.unsqueeze(-2))
        step = torch.where(inside.any(-2), pushed.gather(-2, inside.squeeze(-1).to(torch.uint8).argmax(-1).view(
            -1, 1, 1).expand(-1, 1, 2)).squeeze(-2), step)
        length += (step - q).norm(dim=-1)
        q = step
    return (t - q).norm(dim=-1) < 1e-6, length, closest


def _scenes(count, k, radius, seed, side=2.0):
    """Random starts, targets and disc centres with start and target outside every disc."""
    g = torch.Generator().manual_seed(seed)
    c = side * torch.rand(count * 4, k, 2, generator=g, dtype=torch.float64)
    p = side * torch.rand(count * 4, 2, generator=g, dtype=torch.float64)
    t = side * torch.rand(count * 4, 2, generator=g, dtype=torch.float64)
    outside = lambda x: ((c - x.unsqueeze(-2)).norm(dim=-1) > radius * 1.01).all(-1)  # noqa: E731
    keep = (outside(p) & outside(t)).nonzero().squeeze(-1)[:count]
    return p[keep], t[keep], c[keep]


def test_nothing_in_the_way_is_straight_at_the_target():
    p, t = torch.tensor([[0.0, 0.0], [1.0, 1.0]]), torch.tensor([[2.0, 0.0], [1.0, 3.0]])
    discs = torch.tensor([[[1.0, 1.0]], [[3.0, 2.0]]])  # 0.7 off either segment
    way, found = shortest_way(p, t, discs, torch.full((2, 1), 0.3))
    assert found.all()
    torch.testing.assert_close(way, torch.tensor([[1.0, 0.0], [0.0, 1.0]]))


@pytest.mark.parametrize("offset", [0.1, -0.1])
def test_a_disc_is_passed_on_its_shorter_side(offset):
    p, t = torch.tensor([0.0, 0.0]), torch.tensor([2.0, 0.0])
    way, found = shortest_way(p, t, torch.tensor([[1.0, offset]]), torch.tensor([0.3]))
    assert found and way[0] > 0 and way[1] * offset < 0


def test_the_way_round_one_disc_is_within_the_polygons_bound_of_the_shortest():
    """Round a disc of radius r centred on the segment from (−d, 0) to (d, 0), the shortest way is two tangents
    and the arc between their feet: 2√(d² − r²) + r(π − 2·acos(r/d)). The route's is at most 1/cos(π/s) longer."""
    d, r = 1.0, 0.4
    exact = 2 * math.sqrt(d * d - r * r) + r * (math.pi - 2 * math.acos(r / d))
    p, t = torch.tensor([[-d, 0.0]], dtype=torch.float64), torch.tensor([[d, 0.0]], dtype=torch.float64)
    arrived, length, closest = _trace(p, t, torch.zeros(1, 1, 2, dtype=torch.float64), r, h=0.005, steps=600)
    assert arrived.all()
    assert exact - 1e-3 <= float(length) <= exact / COS + 0.01
    assert float(closest.min()) >= r * COS - 0.005  # a step aims no deeper than the inscribed radius


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])  # float32: the compiled twin, where it is built
def test_following_the_way_arrives_and_keeps_out_of_the_discs(dtype):
    """Random scenes of four discs: wherever the graph finds a way at the start, a point flown along the route
    (and kept out of the discs) arrives, and no step aims deeper into a disc than its inscribed radius (the
    legs at the ends of a way may cut a disc that far, no other leg cuts one)."""
    radius, h = 0.3, 0.02
    p, t, c = (x.to(dtype) for x in _scenes(48, 4, radius, seed=0))
    found = shortest_way(p, t, c, torch.full(c.shape[:-1], radius, dtype=c.dtype))[1]
    assert found.float().mean() > 0.8  # most scenes have a way; the test is over them
    p, t, c = p[found], t[found], c[found]
    arrived, length, closest = _trace(p, t, c, radius, h=h)
    assert arrived.all(), f"{int((~arrived).sum())} of {len(arrived)} did not arrive"
    shrunk = torch.minimum(torch.full_like(closest, radius), (c - t.unsqueeze(-2)).norm(dim=-1))
    assert (closest >= shrunk * COS - h - (1e-9 if dtype == torch.float64 else 1e-5)).all()
    blocked = length > (t - p).norm(dim=-1) + 1e-3
    assert blocked.sum() > 10  # many of the scenes made the way turn


def test_overlapping_discs_leave_no_way_between_them():
    """A wall of three discs whose neighbours overlap (centres 1.9 r apart): the way goes round an end of the
    wall, never between two of its discs."""
    r = 0.3
    wall = torch.tensor([[[1.0, -0.57], [1.0, 0.0], [1.0, 0.57]]], dtype=torch.float64)
    p, t = torch.tensor([[0.0, 0.05]], dtype=torch.float64), torch.tensor([[2.0, 0.05]], dtype=torch.float64)
    q, crossing = p.clone(), None
    for _ in range(300):
        way = route_direction(q.unsqueeze(-2), t.unsqueeze(-2), wall, r, planner="graph").squeeze(-2)
        nxt = q + (t - q).norm(dim=-1, keepdim=True).clamp(max=0.02) * way
        if crossing is None and float(q[0, 0]) < 1.0 <= float(nxt[0, 0]):
            crossing = float(q[0, 1])
        q = nxt
    assert float((t - q).norm()) < 1e-6
    # past the end disc's centre, within a step of its inscribed radius: round the wall's end, not through it
    assert crossing is not None and abs(crossing) > 0.57 + r * COS - 0.02


def test_a_target_in_a_pocket_that_opens_away_from_the_drone():
    """A cup of overlapping discs open to the right, the drone to its left and the target inside it: the way
    goes round the cup and in through its mouth."""
    r = 0.25
    angle = torch.linspace(math.pi / 2, 3 * math.pi / 2, 7, dtype=torch.float64)
    cup = torch.stack([1.0 + 0.6 * angle.cos(), 0.6 * angle.sin()], -1).unsqueeze(0)  # [1, 7, 2], 0.31 apart
    p, t = torch.tensor([[0.0, 0.0]], dtype=torch.float64), torch.tensor([[0.95, 0.0]], dtype=torch.float64)
    assert ((cup - t).norm(dim=-1) > r).all() and ((cup - p).norm(dim=-1) > r).all()
    arrived, length, closest = _trace(p, t, cup, r, h=0.01, steps=500)
    assert arrived.all()
    assert float(closest.min()) >= r * COS - 0.01


def test_a_target_shut_in_keeps_the_local_rule():
    angle = torch.arange(12) * (2 * math.pi / 12)
    ring = torch.stack([2 + 0.5 * angle.cos(), 0.5 * angle.sin()], -1)  # overlapping discs round the target
    p, t = torch.tensor([[0.0, 0.0]]), torch.tensor([[2.0, 0.0]])
    way, found = shortest_way(p, t, ring.unsqueeze(0), torch.full((1, 12), 0.3))
    assert not found.any()
    torch.testing.assert_close(way, torch.tensor([[1.0, 0.0]]))
    graph = route_direction(p, t, ring, 0.3, planner="graph")
    torch.testing.assert_close(graph, route_direction(p, t, ring, 0.3, planner="local"))


def test_a_batch_routes_as_its_rows_do():
    p, t, c = _scenes(12, 3, 0.3, seed=1)
    r = torch.full(c.shape[:-1], 0.3, dtype=c.dtype)
    way, found = shortest_way(p.view(3, 4, 2), t.view(3, 4, 2), c.view(3, 4, 3, 2), r.view(3, 4, 3))
    for i in range(12):
        one, ok = shortest_way(p[i], t[i], c[i], r[i])
        torch.testing.assert_close(way.view(12, 2)[i], one)
        assert bool(ok) == bool(found.view(12)[i])


def test_the_route_observation_carries_the_scenes_planner():
    sc = DroneScenario()
    assert sc.planner == "graph"
    td = MultiDroneEnv(sc, num_envs=64, seed=3).reset()
    p, t, o = td["agents", "position"], td["agents", "target"], td["obstacles", "position"]
    for planner in ("graph", "local"):
        env = MultiDroneEnv(sc.replace(route_planner=planner), num_envs=64, seed=3)
        obs = env.reset()["agents", "observation"]
        way = route_direction(p, t, o, sc.route_radius, team_radius=sc.route_team_radius, planner=planner)
        torch.testing.assert_close(obs[..., -2:], to_frame(heading_frame(p, t), way))
    graph = route_direction(p, t, o, sc.route_radius, team_radius=sc.route_team_radius, planner="graph")
    local = route_direction(p, t, o, sc.route_radius, team_radius=sc.route_team_radius, planner="local")
    assert ((graph - local).norm(dim=-1) > 1e-3).any()  # the two planners differ on these scenes


def test_auto_picks_the_graph_for_small_planar_scenes_only():
    assert DroneScenario().planner == "graph"
    assert DroneScenario(n_drones=6, n_obstacles=4).planner == "graph"
    assert DroneScenario(dim=3).planner == "local"
    assert DroneScenario(n_drones=12, n_obstacles=8, world_size=4.0).planner == "local"
    assert DroneScenario(n_drones=12, n_obstacles=8, world_size=4.0, route_planner="graph").planner == "graph"
    assert DroneScenario(route_planner="local").planner == "local"


def test_bad_planner_input_is_refused():
    with pytest.raises(ValueError, match="route_planner"):
        DroneScenario(route_planner="astar")
    with pytest.raises(ValueError, match="route_planner"):
        DroneScenario(dim=3, route_planner="graph")
    p = torch.zeros(1, 2)
    with pytest.raises(ValueError, match="planner"):
        route_direction(p, p + 1, torch.ones(1, 2), 0.3, planner="astar")
    with pytest.raises(ValueError, match="2-D"):
        route_direction(torch.zeros(1, 3), torch.ones(1, 3), torch.ones(1, 3), 0.3, planner="graph")
    with pytest.raises(ValueError, match=r"\[..., 2\]"):
        shortest_way(torch.zeros(3), torch.ones(3), torch.ones(1, 3), torch.ones(1))
    with pytest.raises(ValueError, match="centre"):
        shortest_way(torch.zeros(2), torch.ones(2), torch.ones(2, 2), torch.ones(3))
    with pytest.raises(ValueError, match="sides"):
        shortest_way(torch.zeros(2), torch.ones(2), torch.ones(1, 2), torch.ones(1), sides=2)


def test_the_route_follower_and_the_encoder_take_the_scenes_planner():
    from safe_torchrl.baselines import GoToTargetController
    from safe_torchrl.envs import DroneObservationEncoder

    sc = DroneScenario()
    td = MultiDroneEnv(sc, num_envs=32, seed=4).reset()
    p, v, t, o = (td[k] for k in (("agents", "position"), ("agents", "velocity"), ("agents", "target"),
                                  ("obstacles", "position")))
    for planner in ("graph", "local"):
        scene = sc.replace(route_planner=planner)
        follower = GoToTargetController.from_scenario(scene, route_radius=scene.route_radius,
                                                      route_team_radius=scene.route_team_radius)
        assert follower.route_planner == planner
        way = route_direction(p, t, o, scene.route_radius, team_radius=scene.route_team_radius, planner=planner)
        torch.testing.assert_close(follower.action(p, v, t, o), follower.action(p, v, t, o, way=way))
        assert DroneObservationEncoder.from_scenario(scene).route_planner == planner
    with pytest.raises(ValueError, match="route_planner"):
        GoToTargetController(0.02, 0.1, route_radius=0.35, route_planner="astar")
    with pytest.raises(ValueError, match="route_planner"):
        DroneObservationEncoder(2.0, 0.1, "route", route_radius=0.35, route_planner="astar")


def _awkward_scenes(seed):
    """Float32 scenes that stress ties and edges: overlapping discs, ends inside discs and on their centres,
    a target on the start, discs of radius 0, clustered and spread worlds, every few sides."""
    g = torch.Generator().manual_seed(seed)
    for trial in range(21):
        e, k, sides, side = 96, [1, 2, 4, 7, 12, 20, 3][trial % 7], [3, 4, 5, 6, 8, 12, 16][trial % 7], [0.5, 2.0, 40.0][trial % 3]
        p, t = side * torch.rand(e, 2, generator=g), side * torch.rand(e, 2, generator=g)
        c = side * torch.rand(e, k, 2, generator=g)
        r = 0.3 * side * torch.rand(e, k, generator=g)
        c[: e // 8, 0] = p[: e // 8]  # the start on a disc's centre
        t[e // 8 : e // 4] = p[e // 8 : e // 4]  # the target on the start
        r[e // 4 : e // 3, 0] = 0.0
        p[e // 3 : e // 2] = c[e // 3 : e // 2, 0] + r[e // 3 : e // 2, :1] / COS * torch.tensor([1.0, 0.0])  # on a corner
        yield p, t, c, r, sides


@pytest.mark.skipif(not native.route_available(), reason="no C compiler: the torch path only")
def test_the_compiled_twin_gives_the_torch_paths_bits():
    """disc_graph.c computes every value as the torch path does (its header): the same direction and the same
    found, bit for bit, on scenes built to put ways on ties and ends on edges."""
    rows = 0
    for p, t, c, r, sides in _awkward_scenes(0):
        way, found = shortest_way(p, t, c, r, sides=sides)
        with native.disabled():
            ref_way, ref_found = shortest_way(p, t, c, r, sides=sides)
        assert torch.equal(found, ref_found)
        assert torch.equal(way, ref_way), (way - ref_way).abs().max()
        rows += len(p)
    assert rows == 21 * 96


@pytest.mark.skipif(not native.route_available(), reason="no C compiler: the torch path only")
def test_the_compiled_twin_takes_float32_without_gradients_only():
    from safe_torchrl.envs.disc_graph import _native_ok

    p, t, c, r = next(_awkward_scenes(1))[:4]
    assert _native_ok(p, t, c, r)
    assert not _native_ok(p.double(), t.double(), c.double(), r.double())
    assert not _native_ok(p.requires_grad_(), t, c, r)
    with torch.no_grad():
        assert _native_ok(p, t, c, r)
    bad = c.clone()
    bad[0, 0, 0] = float("nan")
    assert not _native_ok(p.detach(), t, bad, r)  # a NaN goes to the torch path, which carries it
    way, found = shortest_way(p, t, c, r)  # with the gradient asked for: the torch path, differentiable
    assert way.requires_grad and torch.isfinite(way).all()
