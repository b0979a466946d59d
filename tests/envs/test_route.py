"""The route direction (``observation="route"``): the smallest turn off the target direction that
clears the obstacle cluster blocking the way, checked against a brute-force angular scan; it is
equivariant, never covers the target, is continuous where the way clears, and a greedy drone
that follows it gets round a two-disc wall the straight-at-target controller parks at."""

import math

import pytest
import torch

from safe_torchrl.envs import DroneScenario, encode_observation, heading_frame, to_frame
from safe_torchrl.envs.route import route_direction
from safe_torchrl.envs.simulator import DroneSimulator
from safe_torchrl.safety import HOCBFSafetyLayer

R = 0.4


def _scenes(batch=400, n=3, m=4, seed=0, dim=2):
    g = torch.Generator().manual_seed(seed)
    rand = lambda *s: 2 * torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    return rand(batch, n, dim), rand(batch, n, dim), rand(batch, m, dim)


def _brute_force_turn(p, t, discs_in):
    """The smallest signed turn (rad) of the direction to t that clears the blocking cluster, by scan.

    ``discs_in``: (centre, radius) pairs. Written independently of the module: union-find
    clusters, then a 0.2 mrad angular scan."""
    f = t - p
    heading = math.atan2(f[1], f[0])
    length = float(f.norm())
    discs = []
    for c, radius in discs_in:
        r = min(radius, float((c - t).norm()))
        along = float((c - p) @ f) / length
        foot = p + f / length * min(max(along, 0.0), length)
        discs.append((c, r, along, 0 < along < length and float((c - foot).norm()) < r))
    blocking = [k for k, d in enumerate(discs) if d[3]]
    if not blocking:
        return 0.0
    parent = list(range(len(discs)))

    def root(k):
        while parent[k] != k:
            k = parent[k]
        return k

    for k in range(len(discs)):
        for j in range(k):
            if float((discs[k][0] - discs[j][0]).norm()) < discs[k][1] + discs[j][1]:
                parent[root(k)] = root(j)
    first = min(blocking, key=lambda k: discs[k][2])
    members = [discs[k] for k in range(len(discs)) if root(k) == root(first)]

    def clear(turn):
        for c, r, _, _ in members:
            rel = c - p
            dist = float(rel.norm())
            gap = math.atan2(float(rel[1]), float(rel[0])) - (heading + turn)
            gap = abs((gap + math.pi) % (2 * math.pi) - math.pi)
            if gap < math.asin(min(1.0, r / dist)) - 1e-9:
                return False
        return True

    for step in range(1, 15708):
        for turn in (-2e-4 * step, 2e-4 * step):
            if clear(turn):
                return turn
    return math.pi


@pytest.mark.parametrize("team_radius", [None, 0.25])
def test_the_route_is_the_smallest_turn_that_clears_the_blocking_cluster(team_radius):
    p, t, o = _scenes(batch=60, m=4)
    w = route_direction(p, t, o, R, team_radius=team_radius)
    torch.testing.assert_close(w.norm(dim=-1), torch.ones(w.shape[:-1], dtype=w.dtype))
    turned = 0
    for b in range(p.shape[0]):
        for i in range(p.shape[1]):
            discs = [(c, R) for c in o[b]]
            if team_radius is not None:
                discs += [(p[b, j], team_radius) for j in range(p.shape[1]) if j != i]
            if any(float((c - p[b, i]).norm()) < r for c, r in discs):
                continue  # inside a disc: a state the shield never lets a drone reach
            f = t[b, i] - p[b, i]
            turn = math.atan2(float(f[0] * w[b, i, 1] - f[1] * w[b, i, 0]), float(f @ w[b, i]))
            expected = _brute_force_turn(p[b, i], t[b, i], discs)
            assert turn == pytest.approx(expected, abs=1e-3), (b, i)
            turned += expected != 0.0
    assert turned > 20  # the scenes do exercise blocked routes


def test_nothing_in_the_way_means_straight_at_the_target():
    p = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])
    t = torch.tensor([[[2.0, 0.0], [1.0, 2.0]]])
    far = torch.tensor([[[1.0, -1.5], [1.0, 0.5]]])  # beside drone 0's way (1.5 > R), behind drone 1's start
    w = route_direction(p, t, far, R)
    torch.testing.assert_close(w, torch.tensor([[[1.0, 0.0], [0.0, 1.0]]]))
    torch.testing.assert_close(route_direction(p, t, far[:, :0], R), w)  # no obstacles at all


@pytest.mark.parametrize("dim", [2, 3])
def test_the_route_turns_with_the_scene(dim):
    p, t, o = _scenes(batch=200, dim=dim, seed=1)
    angle = 0.9
    c, s = math.cos(angle), math.sin(angle)
    q = torch.eye(dim, dtype=torch.float64)
    q[:2, :2] = torch.tensor([[c, -s], [s, c]])
    w = route_direction(p, t, o, R)
    torch.testing.assert_close(route_direction(p @ q.T + 0.3, t @ q.T + 0.3, o @ q.T + 0.3, R), w @ q.T)
    if dim == 2:  # and mirrors with it (no ties in random scenes)
        m = torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=torch.float64)
        torch.testing.assert_close(route_direction(p @ m, t @ m, o @ m, R), w @ m)


def test_a_flat_3d_scene_routes_as_in_2d():
    p, t, o = _scenes(batch=200, seed=2)
    lift = lambda x: torch.cat([x, torch.full_like(x[..., :1], 0.7)], -1)  # noqa: E731
    w3 = route_direction(lift(p), lift(t), lift(o), R)
    torch.testing.assert_close(w3[..., :2], route_direction(p, t, o, R))
    torch.testing.assert_close(w3[..., 2], torch.zeros_like(w3[..., 2]))


def test_a_disc_never_covers_the_target():
    o = torch.tensor([[[0.0, 0.0]]])
    t = torch.tensor([[[0.37, 0.0]]])  # within R of the obstacle, beyond its safety distance
    p = torch.tensor([[[0.6, 0.05]]])  # arriving from outside
    w = route_direction(p, t, o, R)
    torch.testing.assert_close(w, (t - p) / (t - p).norm(dim=-1, keepdim=True))
    behind = torch.tensor([[[-0.6, 0.0]]])  # the obstacle between: still goes round it
    assert abs(float(route_direction(behind, t, o, R)[0, 0, 1])) > 0.5


def test_the_turn_vanishes_where_the_way_clears():
    p, t = torch.tensor([[[0.0, 0.0]]]), torch.tensor([[[2.0, 0.0]]])
    for side in (1.0, -1.0):
        grazing = route_direction(p, t, torch.tensor([[[1.0, side * (R - 1e-6)]]]), R)
        clear = route_direction(p, t, torch.tensor([[[1.0, side * (R + 1e-6)]]]), R)
        torch.testing.assert_close(clear, torch.tensor([[[1.0, 0.0]]]))
        assert float((grazing - clear).norm()) < 1e-4
        assert float(grazing[0, 0, 1]) * side < 0  # turned away from the disc


def test_invalid_inputs_fail_clearly():
    p, t, o = _scenes(batch=2)
    with pytest.raises(ValueError, match="radius"):
        route_direction(p, t, o, 0.0)
    with pytest.raises(ValueError, match="team_radius"):
        route_direction(p, t, o, R, team_radius=-1.0)
    with pytest.raises(ValueError, match="share a shape"):
        route_direction(p, t[:, :2], o, R)
    with pytest.raises(ValueError, match="layout='route'"):
        encode_observation(p, p, t, o, 2.0, 0.1, route_radius=R)


@pytest.mark.parametrize("dim", [2, 3])
def test_route_observation_ends_with_the_route_in_the_heading_frame(dim):
    sc = DroneScenario(dim=dim, observation="route")
    p, t, o = _scenes(batch=8, dim=dim, m=sc.n_obstacles)
    v = torch.zeros_like(p)
    args = dict(world_size=sc.world_size, v_max=sc.v_max, target_tolerance=sc.target_tolerance, layout="route")
    obs = encode_observation(p, v, t, o, **args, route_radius=sc.route_radius, route_team_radius=sc.route_team_radius)
    assert obs.shape[-1] == sc.observation_size
    route = route_direction(p, t, o, sc.route_radius, team_radius=sc.route_team_radius)
    torch.testing.assert_close(obs[..., -dim:], to_frame(heading_frame(p, t), route))
    # the discs are the safety discs the shield keeps drones out of
    assert (sc.route_radius, sc.route_team_radius) == (sc.obstacle_safety_distance, sc.team_safety_distance)
    assert DroneScenario(observation="paper").route_radius is None


def _fly_at_the_wall(follow_route, steps=300):
    """One drone, its target behind two obstacles too close to pass between; (distance left, clearance)."""
    sc = DroneScenario(n_drones=1, n_obstacles=2, max_steps=steps)
    sim = DroneSimulator(sc, num_envs=1, seed=0)
    sim.reset()
    sim.position, sim.velocity = torch.tensor([[[0.2, 1.0]]]), torch.zeros(1, 1, 2)
    sim.target = torch.tensor([[[1.8, 1.05]]])
    sim.obstacle_position = torch.tensor([[[1.0, 0.78], [1.0, 1.32]]])  # 0.54 apart: no 0.7 gap
    layer = HOCBFSafetyLayer.from_scenario(sc)
    clearance = math.inf
    for _ in range(steps):
        to_target = sim.target - sim.position
        way = route_direction(sim.position, sim.target, sim.obstacle_position, sc.obstacle_safety_distance
                              + sc.barrier_margin) if follow_route else to_target / to_target.norm(dim=-1, keepdim=True)
        speed = (to_target.norm(dim=-1, keepdim=True) * sc.u_max).sqrt().clamp(max=sc.v_max)
        u = ((way * speed - sim.velocity) / 1.0).clamp(-sc.u_max, sc.u_max)
        sim.step(layer.project(u, sim.position, sim.velocity, sim.obstacle_position, sim.obstacle_radius)["action"])
        gap = (sim.position - sim.obstacle_position).norm(dim=-1) - sc.obstacle_contact_distance
        clearance = min(clearance, float(gap.min()))
    return float(to_target.norm()), clearance


def test_following_the_route_gets_round_a_wall_the_greedy_drone_parks_at():
    parked, clear_parked = _fly_at_the_wall(False)
    home, clear_home = _fly_at_the_wall(True)
    assert parked > 0.5
    assert home < 0.01
    assert clear_parked > 0 and clear_home > 0


def test_the_route_frame_turns_axis_one_along_the_route():
    from tensordict import TensorDict

    from safe_torchrl.models import FrameToWorld, make_actor

    sc = DroneScenario(observation="route")
    p, t, o = (x.float() for x in _scenes(batch=64, m=2))
    obs = encode_observation(p, torch.zeros_like(p), t, o, sc.world_size, sc.v_max, "route",
                             route_radius=sc.route_radius, route_team_radius=sc.route_team_radius)
    td = TensorDict({("agents", "frame_action"): torch.tensor([0.02, 0.0]).expand(64, 3, 2),
                     ("agents", "position"): p, ("agents", "target"): t, ("agents", "observation"): obs}, [64])
    out = FrameToWorld(0.02, route_key=("agents", "observation"))(td)["agents", "nominal_action"]
    way = route_direction(p, t, o, sc.route_radius, team_radius=sc.route_team_radius)
    torch.testing.assert_close(out / out.norm(dim=-1, keepdim=True), way)  # full thrust along the route
    assert out.abs().max() <= 0.02 + 1e-7  # and inside the box
    assert (way[..., 0] * (t - p)[..., 0] + way[..., 1] * (t - p)[..., 1] < 0.999 * (t - p).norm(dim=-1)).sum() > 10
    actor, _ = make_actor(DroneScenario(observation="route"), "hocbf")
    assert isinstance(actor[2], FrameToWorld) and actor[2].route



def _chain_graph(batch, k, p_link, seed):
    """Random symmetric overlap relations [batch, 1, k, k] with long chains, some discs absent."""
    g = torch.Generator().manual_seed(seed)
    order = torch.argsort(torch.rand(batch, k, generator=g), dim=-1)
    link = torch.zeros(batch, k, k, dtype=torch.bool)
    rows = torch.arange(batch).unsqueeze(-1)
    link[rows, order[:, :-1], order[:, 1:]] = torch.rand(batch, k - 1, generator=g) < 0.9  # a path through all
    link |= torch.rand(batch, k, k, generator=g) < p_link
    link = link | link.mT
    present = torch.rand(batch, k, generator=g) < 0.9
    link &= present.unsqueeze(-1) & present.unsqueeze(-2)
    link |= torch.diag_embed(present)
    nearest = torch.randint(0, k, (batch, 1), generator=g)
    return link.unsqueeze(1), nearest.unsqueeze(1)


@pytest.mark.parametrize("k", [1, 2, 5, 17, 60])
def test_the_cluster_grown_from_the_nearest_disc_is_its_transitive_closure(k):
    from safe_torchrl.envs.route import _cluster

    for p_link, seed in ((0.0, 0), (0.02, 1), (0.3, 2)):
        link, nearest = _chain_graph(64, k, p_link, seed)
        squared, grown = _cluster(link, nearest, squaring=True), _cluster(link, nearest, squaring=False)
        assert torch.equal(squared, grown)
        # and both are reachability, checked by a breadth-first search per graph
        for b in range(0, 64, 7):
            adj, start = link[b, 0], int(nearest[b, 0, 0])
            seen, todo = ({start} if adj[start, start] else set()), [start] if adj[start, start] else []
            while todo:
                j = todo.pop()
                for nxt in adj[j].nonzero().flatten().tolist():
                    if nxt not in seen:
                        seen.add(nxt)
                        todo.append(nxt)
            assert set(grown[b, 0].nonzero().flatten().tolist()) == seen


def test_a_swarm_routes_the_same_whichever_way_the_cluster_is_found(monkeypatch):
    import safe_torchrl.envs.route as route

    g = torch.Generator().manual_seed(3)
    p, t = 6 * torch.rand(4, 24, 2, generator=g), 6 * torch.rand(4, 24, 2, generator=g)
    o = 6 * torch.rand(4, 16, 2, generator=g)  # 16 obstacles + 23 teammates: 39 discs per drone
    monkeypatch.setattr(route, "SQUARING_MAX", 10_000)
    squared = route_direction(p, t, o, R, team_radius=0.25)
    monkeypatch.setattr(route, "SQUARING_MAX", 0)
    grown = route_direction(p, t, o, R, team_radius=0.25)
    assert torch.equal(squared, grown)
    assert (squared != (t - p) / (t - p).norm(dim=-1, keepdim=True)).any()  # some routes do turn


def test_the_route_reads_each_drones_nearest_discs():
    """max_discs: with at least as many as there are discs the route is unchanged; with fewer, it is the route
    computed from the nearest discs alone (by surface distance), so a crowd far away changes nothing; 0 is refused."""
    g = torch.Generator().manual_seed(4)
    p, t = torch.tensor([[0.0, 0.0]]), torch.tensor([[3.0, 0.0]])
    wall = torch.tensor([[1.0, -0.2], [1.0, 0.25], [1.0, 0.7]])  # a wall ahead, chained by overlap
    far = 20.0 + 5 * torch.rand(200, 2, generator=g)  # a crowd far behind the target
    both = torch.cat([wall, far])
    near_only = route_direction(p, t, wall, radius=0.3)
    torch.testing.assert_close(route_direction(p, t, both, radius=0.3, max_discs=3), near_only)
    assert not torch.allclose(near_only, torch.tensor([[1.0, 0.0]]))  # the wall turns the route
    sc = DroneScenario(n_drones=6, n_obstacles=4, world_size=3.0, observation="route")
    sim = DroneSimulator(sc, 32, seed=1)
    sim.reset()
    pos, tgt, obs = sim.position, sim.target, sim.obstacle_position
    full = route_direction(pos, tgt, obs, sc.route_radius, team_radius=sc.route_team_radius, max_discs=10**6)
    torch.testing.assert_close(route_direction(pos, tgt, obs, sc.route_radius, team_radius=sc.route_team_radius), full)
    with pytest.raises(ValueError, match="max_discs"):
        route_direction(p, t, wall, radius=0.3, max_discs=0)
