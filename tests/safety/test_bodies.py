"""Barriers beyond discs (safe_torchrl.safety.bodies): each kind's separation m − M is the exact
distance from a stopping segment to the body (and never more), and behind the layer no sampled
position comes within the safety distance of a box, polygon, segment or half-space, nor of a body a
user writes outside the package, from safe starts under adversarial pushes, at margin 0 and dt up to 2 s.

Distances here are computed independently: a point's exact distance to each body, minimised over
dense samples of the segment."""

import math

import pytest
import torch

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.safety import HOCBFSafetyLayer, HOCBFSafetyTransform
from safe_torchrl.safety.bodies import Barrier, Boxes, ConvexBarrier, Discs, HalfSpaces, Polygons, Segments

F64 = torch.float64


# ------------------------------------------------------------------ independent point distances
def _point_segment_distance(q, a, b):
    """‖q − closest point of [a, b]‖ for q [..., d], a/b broadcastable."""
    ab = b - a
    t = ((q - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-300)
    return (q - (a + t.clamp(0, 1).unsqueeze(-1) * ab)).norm(dim=-1)


def _distance_to_box(q, c, h, R):
    """q [..., K, d] to boxes (c, h [K, d], R [K, d, d]): 0 inside."""
    local = (R.transpose(-1, -2) @ (q - c).unsqueeze(-1)).squeeze(-1)
    return (local.abs() - h).clamp_min(0).norm(dim=-1)


def _distance_to_polygon(q, v):
    """q [..., K, 2] to convex polygons v [K, V, 2]: 0 inside."""
    a, b = v, v.roll(-1, -2)
    edge = _point_segment_distance(q.unsqueeze(-2), a, b).amin(-1)
    e, w = b - a, q.unsqueeze(-2) - a
    cross = e[..., 0] * w[..., 1] - e[..., 1] * w[..., 0]
    inside = (cross >= 0).all(-1) | (cross <= 0).all(-1)
    return torch.where(inside, torch.zeros_like(edge), edge)


def _segment_distance(start, reach, point_distance, samples=1001):
    """min over the segment [start, start + reach] ([..., d]) of point_distance(q) [..., K]."""
    t = torch.linspace(0, 1, samples, dtype=start.dtype)
    q = start.unsqueeze(-2) + t.view(-1, 1) * reach.unsqueeze(-2)  # [..., S, d]
    return point_distance(q.unsqueeze(-2)).amin(-2)  # [..., S, K] → [..., K]


def _rotations(k, d, g):
    if d == 2:
        angle = 2 * math.pi * torch.rand(k, generator=g, dtype=F64)
        c, s = angle.cos(), angle.sin()
        return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
    q, _ = torch.linalg.qr(torch.randn(k, 3, 3, generator=g, dtype=F64))
    return q


def _convex_polygons(k, g, centre_scale=1.0):
    """k random convex polygons: 3–7 sorted angles on an ellipse, rotated, around random centres."""
    polys = []
    for _ in range(k):
        v = int(torch.randint(3, 8, (1,), generator=g))
        angle = (2 * math.pi * torch.rand(v, generator=g, dtype=F64)).sort().values
        axes = 0.1 + 0.3 * torch.rand(2, generator=g, dtype=F64)
        pts = torch.stack([axes[0] * angle.cos(), axes[1] * angle.sin()], -1)
        polys.append(pts + centre_scale * (2 * torch.rand(2, generator=g, dtype=F64) - 1))
    # a common V: repeat the last vertex (a zero-length edge changes neither support nor distances)
    V = 7
    return torch.stack([torch.cat([p, p[-1:].expand(V - p.shape[0], 2)]) for p in polys])


def _kinds(d, g, k=5):
    """(barrier, exact point distance q [..., K, d] → [..., K]) for every kind in d dimensions."""
    c = 2 * torch.rand(k, d, generator=g, dtype=F64) - 1
    h = 0.05 + 0.3 * torch.rand(k, d, generator=g, dtype=F64)
    R = _rotations(k, d, g)
    radius = 0.05 * torch.rand(k, generator=g, dtype=F64)
    a, b = 2 * torch.rand(k, d, generator=g, dtype=F64) - 1, 2 * torch.rand(k, d, generator=g, dtype=F64) - 1
    normal = torch.randn(k, d, generator=g, dtype=F64)
    normal = normal / normal.norm(dim=-1, keepdim=True)
    offset = -1.5 + 0.5 * torch.rand(k, generator=g, dtype=F64)
    kinds = {
        "axis-aligned boxes": (Boxes(c, h), lambda q: _distance_to_box(q, c, h, torch.eye(d, dtype=F64).expand(k, d, d))),
        "rotated rounded boxes": (Boxes(c, h, rotation=R, radius=radius),
                                  lambda q: _distance_to_box(q, c, h, R) - radius),
        "capsules": (Segments(a, b, radius=radius), lambda q: _point_segment_distance(q, a, b) - radius),
        "half-spaces": (HalfSpaces(normal, offset), lambda q: (q * normal).sum(-1) - offset),
        "discs": (Discs(c, radius=0.1 + radius), lambda q: (q - c).norm(dim=-1) - 0.1 - radius),
    }
    if d == 2:
        v = _convex_polygons(k, g)
        kinds["polygons"] = (Polygons(v, radius=radius), lambda q: _distance_to_polygon(q, v) - radius)
    return kinds


@pytest.mark.parametrize("d", [2, 3])
def test_the_separation_is_the_distance_from_the_segment_to_the_body(d):
    g = torch.Generator().manual_seed(d)
    for name, (barrier, distance) in _kinds(d, g).items():
        start = 2.5 * torch.rand(256, 1, d, generator=g, dtype=F64) - 1.25  # [B, N=1, d]
        reach = 0.6 * (2 * torch.rand(256, 1, d, generator=g, dtype=F64) - 1)
        geo = barrier.at_bodies(barrier.geometry(), F64, "cpu")
        n, m, M = barrier.separation(start.unsqueeze(-2), reach.unsqueeze(-2), geo)
        sep = (m - M - torch.as_tensor(barrier.radius(geo))).squeeze(1)  # [B, K]
        brute = _segment_distance(start[:, 0], reach[:, 0], distance)  # [B, K]
        torch.testing.assert_close(n.norm(dim=-1), torch.ones_like(m), msg=name)
        # never more than the distance (soundness), and equal to it where the segment is clear (exactness)
        slack = reach.norm(dim=-1) / 1000 + 1e-9  # (twice the samples' spacing error)
        assert bool((sep <= brute + slack).all()), name
        clear = brute > 1e-3
        assert clear.float().mean() > 0.3, name
        if name == "half-spaces":
            torch.testing.assert_close(sep, brute, atol=1e-9, rtol=0, msg=name)
        else:
            err = (brute - sep)[clear]
            assert float(err.abs().max()) <= float(slack.max()) + 1e-9, (name, float(err.abs().max()))


def _simulate(layer, barrier_distance, p, steps, dt, u_max, v_max, g, geometry=None, target=None):
    """ZOH double integrator behind the layer, the nominal pushing each drone at its target (or at the
    bodies) with noise; returns (smallest gap to the safety distance over every sample, slack share)."""
    v = torch.zeros_like(p)
    worst, slack_steps, total = float("inf"), 0, 0
    empty = p.new_zeros(p.shape[0], 0, p.shape[-1]), p.new_zeros(p.shape[0], 0)
    for _ in range(steps):
        way = target - p
        push = u_max * way / way.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        nominal = push + 0.5 * u_max * (2 * torch.rand(p.shape, generator=g, dtype=p.dtype) - 1)
        out = layer.project(nominal, p, v, *empty, barrier_geometry=geometry)
        u = out["action"]
        slack_steps += int((out["slack"] > 0).sum())
        total += out["slack"].numel()
        p = p + v * dt + 0.5 * u * dt * dt
        v = v + u * dt
        speed = v.norm(dim=-1, keepdim=True)
        v = torch.where(speed > v_max, v * v_max / speed, v)
        worst = min(worst, float(barrier_distance(p).min()))
    return worst, slack_steps / total


@pytest.mark.parametrize("d,dt", [(2, 0.5), (2, 2.0), (3, 0.5), (3, 2.0)])
def test_no_sampled_position_comes_within_the_safety_distance(d, dt):
    """Every kind at once, margin 0, drones pushed through the bodies at their targets across the world."""
    g = torch.Generator().manual_seed(10 * d + int(dt))
    sc = DroneScenario(dim=d, n_drones=3, n_obstacles=0, barrier_margin=0.0, dt=dt)
    kinds = _kinds(d, g, k=4)
    barriers = [b for b, _ in kinds.values()]
    layer = HOCBFSafetyLayer.from_scenario(sc, barriers=barriers, escape_distance=None)
    r = sc.drone_radius

    def gap(q):  # the smallest distance to any body minus the drone's radius, [B, N] → scalar min
        return torch.stack([dist(q.unsqueeze(-2)).amin(-1) for _, dist in kinds.values()]).amin(0) - r

    B = 96
    # safe starts at rest: rejection-sample positions clear of every body by δ = r_d (margin 0), and teammates
    p = torch.empty(B, 3, d, dtype=F64)
    filled = torch.zeros(B, 3, dtype=torch.bool)
    while not bool(filled.all()):
        cand = 2.4 * torch.rand(B, 3, d, generator=g, dtype=F64) - 1.2
        ok = (gap(cand) > 1e-3) & ~filled
        p = torch.where(ok.unsqueeze(-1), cand, p)
        filled |= ok
    team = (p.unsqueeze(-2) - p.unsqueeze(-3)).norm(dim=-1) + 1e3 * torch.eye(3, dtype=F64)
    keep = (team > 2 * r + 1e-3).flatten(-2).all(-1)
    p = p[keep]
    target = -p + 0.2 * torch.randn(p.shape, generator=g, dtype=F64)  # across the world, through the bodies
    worst, slack = _simulate(layer, gap, p, steps=120, dt=dt, u_max=sc.u_max, v_max=sc.v_max, g=g, target=target)
    assert slack == 0.0  # from safe starts a safe action always exists
    assert worst >= -1e-9, f"a sampled position came {-worst:.3g} km inside a body's safety distance"
    assert worst < 0.02  # the drones were pressed against the bodies: the rows were exercised


@pytest.mark.parametrize("d", [2, 3])
def test_discs_as_a_barrier_give_the_built_in_obstacle_rows(d):
    """The scene's obstacles passed as a keyed Discs barrier instead: the same safe actions."""
    sc = DroneScenario(dim=d, n_drones=4, n_obstacles=5)
    td = MultiDroneEnv(sc, num_envs=64, seed=d).reset()
    g = torch.Generator().manual_seed(d)
    p, v = td["agents", "position"].double(), (sc.v_max / 2) * (2 * torch.rand(64, 4, d, generator=g, dtype=F64) - 1)
    o, r = td["obstacles", "position"].double(), td["obstacles", "radius"].double()
    nominal = sc.u_max * (2 * torch.rand(64, 4, d, generator=g, dtype=F64) - 1)
    built_in = HOCBFSafetyLayer.from_scenario(sc, escape_distance=None).project(nominal, p, v, o, r)
    as_barrier = HOCBFSafetyLayer.from_scenario(sc, escape_distance=None,
                                                barriers=[Discs(("obstacles", "position"), radius=("obstacles", "radius"))])
    none = o[:, :0], r[:, :0]
    out = as_barrier.project(nominal, p, v, *none, barrier_geometry=[{"centre": o, "radius": r}])
    assert float((built_in["intervention"] > 1e-6).double().mean()) > 0.05  # the rows bind somewhere
    torch.testing.assert_close(out["action"], built_in["action"], atol=1e-9, rtol=0)


def test_a_keyed_barrier_reads_its_geometry_per_scene_through_the_transform():
    """Per-scene polygons under a key: the layer's and the transform's in_keys carry it, a missing key is named,
    and an env rollout behind the transform keeps every drone clear of its own scene's polygons."""
    g = torch.Generator().manual_seed(5)
    sc = DroneScenario(n_drones=3, n_obstacles=2, barrier_margin=0.0)
    E = 16
    key = ("buildings", "vertices")
    poly = torch.stack([_convex_polygons(3, g, centre_scale=0.5) + 1.0 for _ in range(E)])  # [E, K, V, 2]
    transform = HOCBFSafetyTransform.from_scenario(sc, barriers=[Polygons(key)])
    assert key in transform.layer.in_keys and key in transform.in_keys_inv
    with pytest.raises(KeyError, match="buildings"):
        transform.layer.barrier_geometry(MultiDroneEnv(sc, num_envs=2, seed=0).reset())

    def gap(q):
        return _distance_to_polygon(q.unsqueeze(-2), poly.unsqueeze(1)).amin(-1) - sc.drone_radius

    env = MultiDroneEnv(sc, num_envs=E, seed=7)
    td = env.reset()
    clear = gap(td["agents", "position"].to(F64)) > 0.05  # scenes whose drones start clear of the polygons
    scenes = clear.all(-1)
    assert scenes.float().mean() > 0.2
    worst = float("inf")
    for _ in range(60):
        td.set(key, poly.to(td["agents", "position"].dtype))
        td.set(("agents", "action"), sc.u_max * (td["agents", "target"] - td["agents", "position"]).sign())
        td = transform.inv(td)
        td = env.step(td)["next"]
        worst = min(worst, float(gap(td["agents", "position"].to(F64))[scenes].min()))
    assert worst >= -1e-6


class NoFlyHalfPlane(Barrier):
    """A user's own kind, written against the interface only: {q : nᵀq ≤ offset} is out of bounds."""

    fields = {"normal": 1, "offset": 0}

    def __init__(self, normal, offset):
        super().__init__(normal=normal, offset=offset)

    def separation(self, start, reach, geometry):
        n = geometry["normal"] / geometry["normal"].norm(dim=-1, keepdim=True)
        n = n.expand(torch.broadcast_shapes(start.shape, n.shape))
        ends = torch.stack([(n * start).sum(-1), (n * (start + reach)).sum(-1)])
        return n, ends.amin(0), geometry["offset"].expand(n.shape[:-1])


class Discs(ConvexBarrier):
    """A user's convex body through the closest-points interface: discs (c, R), as a user would write them."""

    fields = {"centre": 1, "radius": 0}
    radius_field = "radius"

    def __init__(self, centre, radius):
        super().__init__(centre=centre, radius=radius)

    def centre(self, geometry):
        return geometry["centre"]

    def closest(self, start, reach, geometry):
        c = geometry["centre"]
        t = (((c - start) * reach).sum(-1) / (reach * reach).sum(-1).clamp_min(1e-300)).clamp(0, 1)
        q = start + t.unsqueeze(-1) * reach
        return torch.broadcast_tensors(q, c)

    def support(self, n, geometry):
        return (n * geometry["centre"]).sum(-1)  # the radius is the safety distance's (radius_field)


def test_a_users_own_body_and_no_fly_half_plane_fly_behind_the_layer():
    g = torch.Generator().manual_seed(11)
    sc = DroneScenario(n_drones=3, n_obstacles=0, barrier_margin=0.0, dt=1.0)
    centre = torch.tensor([[0.0, 0.0], [0.6, -0.3]], dtype=F64)
    radius = torch.tensor([0.3, 0.2], dtype=F64)
    normal, offset = torch.tensor([[1.0, 1.0]], dtype=F64) / math.sqrt(2), torch.tensor([-0.7], dtype=F64)
    layer = HOCBFSafetyLayer.from_scenario(sc, barriers=[Discs(centre, radius), NoFlyHalfPlane(normal, offset)],
                                           escape_distance=None)
    unit = normal / normal.norm()

    def gap(q):
        discs = ((q.unsqueeze(-2) - centre).norm(dim=-1) - radius).amin(-1)
        plane = (q * unit).sum(-1) - offset
        return torch.minimum(discs, plane) - sc.drone_radius

    p = torch.tensor([[[0.9, 0.9], [-0.3, 1.0], [1.0, -0.3]]], dtype=F64).expand(64, 3, 2).clone()
    p = p + 0.02 * torch.randn(p.shape, generator=g, dtype=F64)
    assert float(gap(p).min()) > 0
    target = torch.tensor([-1.2, -1.2], dtype=F64).expand_as(p)  # behind the discs and the forbidden side
    worst, slack = _simulate(layer, gap, p, steps=150, dt=sc.dt, u_max=sc.u_max, v_max=sc.v_max, g=g, target=target)
    assert slack == 0.0 and worst >= -1e-9
    assert worst < 0.05  # the drones were pressed against the bodies: the rows were exercised


def test_bad_barriers_are_refused():
    sc = DroneScenario()
    with pytest.raises(ValueError, match="rows='discrete'"):
        HOCBFSafetyLayer.from_scenario(sc, rows="continuous", margin=1.0, barriers=[Boxes([[0.0, 0.0]], [[0.1, 0.1]])])
    with pytest.raises(ValueError, match="barriers"):
        HOCBFSafetyLayer.from_scenario(sc, barriers=["box"])
    with pytest.raises(ValueError, match="half_size must be > 0"):
        Boxes([[0.0, 0.0]], [[0.1, 0.0]])
    with pytest.raises(ValueError, match="convex"):
        Polygons([[[0.0, 0.0], [1.0, 0.0], [0.2, 0.2], [0.0, 1.0]]])
    with pytest.raises(ValueError, match="orthonormal"):
        Boxes([[0.0, 0.0]], [[0.1, 0.1]], rotation=[[[1.0, 0.5], [0.0, 1.0]]])
    with pytest.raises(ValueError, match="NaN"):
        Segments([[0.0, float("nan")]], [[1.0, 0.0]])


def test_small_drones_keep_their_own_radii():
    """Per-drone radii: two r = 0.05 drones pushed head-on, beside an r = 0.25 one, stop at their own 0.1 (not at the
    largest radius's 0.5), and never come nearer than r_i + r_j; a pair beside the large drone keeps r_i + 0.25."""
    g = torch.Generator().manual_seed(3)
    sc = DroneScenario(n_drones=4, n_obstacles=0, barrier_margin=0.0)
    radii = torch.tensor([0.05, 0.05, 0.25, 0.05], dtype=F64)
    layer = HOCBFSafetyLayer.from_scenario(sc, drone_radius=radii, escape_distance=None)
    p = torch.tensor([[[-0.6, 0.0], [0.6, 0.0], [0.0, 1.2], [0.0, 0.2]]], dtype=F64).expand(8, 4, 2).clone()
    p[..., 1] += 0.002 * torch.randn(p[..., 1].shape, generator=g, dtype=F64)
    target = torch.tensor([[[0.8, 0.0], [-0.8, 0.0], [0.0, 0.0], [0.0, 1.5]]], dtype=F64).expand_as(p)
    sum_r = radii.unsqueeze(-1) + radii

    def gap(q):  # [B, N]: each drone's smallest distance to a teammate less r_i + r_j
        return ((q.unsqueeze(-2) - q.unsqueeze(-3)).norm(dim=-1) - sum_r + 1e3 * torch.eye(4, dtype=F64)).amin(-1)

    v = torch.zeros_like(p)
    worst, closest_small = float("inf"), float("inf")
    empty = p.new_zeros(p.shape[0], 0, 2), p.new_zeros(p.shape[0], 0)
    for _ in range(200):
        d = target - p
        out = layer.project(sc.u_max * d / d.norm(dim=-1, keepdim=True).clamp_min(1e-9), p, v, *empty)
        assert float(out["slack"].max()) == 0.0
        u = out["action"]
        p, v = p + v * sc.dt + 0.5 * u * sc.dt**2, v + u * sc.dt
        speed = v.norm(dim=-1, keepdim=True)
        v = torch.where(speed > sc.v_max, v * sc.v_max / speed, v)
        worst = min(worst, float(gap(p).min()))
        closest_small = min(closest_small, float((p[:, 0] - p[:, 1]).norm(dim=-1).min()))
    assert worst >= -1e-9
    assert closest_small < 0.2  # they came within their own 0.1 + a little, far inside the 0.5 of the largest radius
    with pytest.raises(ValueError, match="rows='discrete'"):
        HOCBFSafetyLayer.from_scenario(sc, drone_radius=radii, rows="continuous", margin=1.0)
    with pytest.raises(ValueError, match="> 0"):
        HOCBFSafetyLayer.from_scenario(sc, drone_radius=[0.05, -0.1])
    with pytest.raises(ValueError, match="per-drone radii"):
        layer.project(torch.zeros(1, 3, 2), torch.zeros(1, 3, 2), torch.zeros(1, 3, 2), torch.zeros(1, 0, 2), torch.zeros(1, 0))


def test_a_mover_at_its_declared_bounds_never_reaches_a_drone():
    """A disc crossing a row of drones at rest, at half their top speed, keyed per step: behind Movers the drones
    get out of its way; no sampled contact, and none while the shield reads healthy; no bound is refused."""
    from safe_torchrl.safety.bodies import Movers
    sc = DroneScenario(n_drones=4, n_obstacles=0, barrier_margin=0.0)
    speed, R = 0.5 * sc.v_max, 0.1
    layer = HOCBFSafetyLayer.from_scenario(sc, barriers=[Movers(("movers", "position"), radius=R, max_speed=speed,
                                                                dt=sc.dt)], escape_distance=None)
    B = 16
    g = torch.Generator().manual_seed(2)
    p = torch.stack([torch.linspace(-0.6, 0.6, 4, dtype=F64), torch.zeros(4, dtype=F64)], -1).expand(B, 4, 2).clone()
    p[..., 1] += 0.05 * (2 * torch.rand(B, 4, generator=g, dtype=F64) - 1)
    o = torch.stack([0.8 * (2 * torch.rand(B, generator=g, dtype=F64) - 1), torch.full((B,), -1.5, dtype=F64)], -1)
    w = torch.tensor([0.0, speed], dtype=F64)  # straight up through the row
    v = torch.zeros_like(p)
    contact_steps, slack_steps, closest = 0, 0, float("inf")
    for _ in range(80):
        geometry = [{"centre": o.unsqueeze(-2), "radius": torch.tensor([R], dtype=F64), "velocity": torch.zeros(1, 2)}]
        out = layer.project(torch.zeros_like(p), p, v, p.new_zeros(B, 0, 2), p.new_zeros(B, 0), barrier_geometry=geometry)
        u = out["action"]
        p, v = p + v * sc.dt + 0.5 * u * sc.dt**2, v + u * sc.dt
        speed_now = v.norm(dim=-1, keepdim=True)
        v = torch.where(speed_now > sc.v_max, v * sc.v_max / speed_now, v)
        o = o + w * sc.dt  # the mover keeps its bound
        gap = (p - o.unsqueeze(-2)).norm(dim=-1) - R - sc.drone_radius
        contact_steps += int((gap < 0).sum())
        slack_steps += int((out["slack"] > 0).sum())
        closest = min(closest, float(gap.min()))
    assert contact_steps == 0
    # slower than the drones: a safe action almost always exists (a drone squeezed between the mover and a
    # teammate may need a little slack, which the diagnostics report)
    assert slack_steps <= 0.01 * 80 * B * 4
    assert closest < 0.1  # it came close: the rows were exercised
    with pytest.raises(ValueError, match="max_speed"):
        Movers([[0.0, 0.0]], radius=0.1, dt=0.5)
    with pytest.raises(ValueError, match="dt"):
        Movers([[0.0, 0.0]], radius=0.1, max_speed=0.1)
