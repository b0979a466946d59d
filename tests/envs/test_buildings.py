"""Buildings in DroneScenario: validation, sampling, the way round them, contacts, observation, shield."""

import math

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictSequential

from safe_torchrl.baselines import GoToTargetController
from safe_torchrl.envs import DroneObservationEncoder, DroneScenario, MultiDroneEnv
from safe_torchrl.envs.buildings import BuildingGraph, box_distance, segment_clear
from safe_torchrl.envs.route import route_direction
from safe_torchrl.envs.sampling import SceneSamplingError, sample_scene
from safe_torchrl.evaluation import evaluate
from safe_torchrl.safety import HOCBFSafetyLayer, HOCBFSafetyTransform
from safe_torchrl.safety.bodies import Boxes

CITY = ((0.3, 0.3, 0.9, 0.9), (1.6, 0.3, 2.2, 0.9), (2.56, 0.3, 3.1, 0.9), (0.3, 1.6, 0.9, 2.2),
        (1.6, 1.6, 2.2, 2.2), (2.9, 1.6, 3.1, 2.2))


def city(**kw):
    base = dict(n_drones=3, n_obstacles=1, world_size=3.4, max_steps=60, buildings=CITY)
    base.update(kw)
    return DroneScenario(**base)


# ---------------------------------------------------------------------------------------- scenario
def test_buildings_are_normalised_from_lists():
    sc = DroneScenario(world_size=3.0, buildings=[[1, 1, 2, 2]])
    assert sc.buildings == ((1.0, 1.0, 2.0, 2.0),) and sc.n_buildings == 1
    assert sc.observation_size == DroneScenario(world_size=3.0).observation_size + 3  # offset (2) and distance


@pytest.mark.parametrize("buildings, words", [
    ([[1.0, 1.0, 2.0]], "4 finite numbers"),           # 2-D needs 4
    ([[2.0, 1.0, 1.0, 2.0]], "low < high"),             # low > high in x
    ([[1.0, 1.0, 2.0, 3.5]], "low < high <= world_size"),  # beyond the world
    ([[1.0, float("nan"), 2.0, 2.0]], "finite"),
    (5, "a sequence of boxes"),
])
def test_bad_buildings_are_refused_by_name(buildings, words):
    with pytest.raises(ValueError, match="DroneScenario.buildings") as err:
        DroneScenario(world_size=3.0, buildings=buildings)
    assert words in str(err.value)


def test_a_world_full_of_buildings_cannot_be_sampled():
    with pytest.raises(ValueError, match="cannot be sampled"):
        DroneScenario(world_size=2.0, buildings=[[0.0, 0.0, 2.0, 1.95]], n_obstacles=0)


# ---------------------------------------------------------------------------------------- geometry
def test_box_distance_and_segment_clear():
    low, high = torch.tensor([[1.0, 1.0]]), torch.tensor([[2.0, 2.0]])
    p = torch.tensor([[0.0, 1.5], [1.5, 1.5], [3.0, 3.0]])
    assert torch.allclose(box_distance(p, low, high)[:, 0], torch.tensor([1.0, 0.0, math.sqrt(2)]))
    assert torch.allclose(box_distance(p, low, high, math.inf)[:, 0], torch.tensor([1.0, 0.0, 1.0]))
    a, b = torch.tensor([[0.0, 1.5], [0.0, 0.5], [0.0, 0.85]]), torch.tensor([[3.0, 1.5], [3.0, 0.5], [3.0, 0.85]])
    assert segment_clear(a, b, low, high, 0.1).tolist() == [False, True, True]
    assert segment_clear(a, b, low, high, 0.2).tolist() == [False, True, False]


def test_the_way_round_one_box_is_the_shortest():
    """p and t on either side of a square: the shortest way passes two pushed-out corners, and is
    shorter than any way through the far side."""
    low, high = torch.tensor([[1.0, 0.0]], dtype=torch.float64), torch.tensor([[2.0, 2.0]], dtype=torch.float64)
    c = 0.1
    graph = BuildingGraph(low, high, c, offset=1.0)
    p, t = torch.tensor([[0.5, 1.5]], dtype=torch.float64), torch.tensor([[2.5, 1.5]], dtype=torch.float64)
    way, length = graph.waypoint(p, t)
    corner_a, corner_b = torch.tensor([1 - c, 2 + c], dtype=torch.float64), torch.tensor([2 + c, 2 + c], dtype=torch.float64)
    expect = (corner_a - p[0]).norm() + (corner_b - corner_a).norm() + (t[0] - corner_b).norm()
    assert torch.allclose(way[0], corner_a.double()) and math.isclose(float(length[0]), float(expect), rel_tol=1e-12)
    # in sight: the target itself, at its straight distance
    t = torch.tensor([[2.5, 2.5]], dtype=torch.float64)
    way, length = graph.waypoint(torch.tensor([[0.5, 2.5]], dtype=torch.float64), t)
    assert torch.equal(way[0], t[0]) and math.isclose(float(length[0]), 2.0)


def test_an_enclosed_target_has_no_way():
    ring = torch.tensor([[0.0, 0.0, 3.0, 0.5], [0.0, 2.5, 3.0, 3.0], [0.0, 0.0, 0.5, 3.0], [2.5, 0.0, 3.0, 3.0]])
    graph = BuildingGraph(ring[:, :2], ring[:, 2:], 0.15)
    _, length = graph.waypoint(torch.tensor([[1.5, 1.5], [-1.0, 1.5]]), torch.tensor([[4.0, 1.5], [4.0, 1.5]]))
    assert math.isinf(float(length[0])) and math.isfinite(float(length[1]))


def test_route_takes_the_shorter_end_of_a_wall_whichever_side_the_target_leans():
    """Beside a long wall with the target behind it, a local rule turns to the side the target leans to, and
    dithers as the drone passes the target's abscissa. The way round takes the end with the shorter way:
    west up to x ≈ 1.65 (where both ways are 3.7 km), east beyond, the same on both sides of the target's x."""
    sc = DroneScenario(world_size=4.0, n_obstacles=0, n_drones=1, buildings=[[0.5, 1.0, 3.0, 1.5]])
    graph = sc.building_graph()
    target = torch.tensor([[1.85, 0.5]])

    def side(x):  # the drone 0.16 above the wall's top face
        route = route_direction(torch.tensor([[x, 1.66]]), target, torch.zeros(0, 2), 0.35, graph=graph)
        return float(torch.sign(route[0, 0]))

    assert [side(x) for x in (0.8, 1.2, 1.5, 1.6)] == [-1.0] * 4
    assert [side(x) for x in (1.7, 1.8, 1.9, 2.1, 2.6)] == [1.0] * 5


# ---------------------------------------------------------------------------------------- sampling
def test_sampled_scenes_keep_clear_of_buildings_and_have_a_way():
    sc = city()
    scene = sample_scene(sc, 256, torch.Generator().manual_seed(0))
    low, high = sc.building_bounds()
    for key in ("position", "target"):
        assert bool((box_distance(scene[key], low, high, math.inf) > sc.building_safety_distance).all())
    assert bool((box_distance(scene["obstacle_position"], low, high) > sc.obstacle_radius).all())
    assert bool(torch.isfinite(sc.building_graph().waypoint(scene["position"], scene["target"])[1]).all())


def test_a_ring_city_only_pairs_sides_that_connect():
    """A closed ring of buildings: inside and outside are both sampled, never a start and target apart."""
    ring = [[0.5, 0.5, 3.5, 0.9], [0.5, 3.1, 3.5, 3.5], [0.5, 0.5, 0.9, 3.5], [3.1, 0.5, 3.5, 3.5]]
    sc = DroneScenario(world_size=4.0, n_obstacles=0, n_drones=2, buildings=ring)
    scene = sample_scene(sc, 200, torch.Generator().manual_seed(1))
    inside = lambda x: ((x > 0.9) & (x < 3.1)).all(-1)  # noqa: E731
    assert torch.equal(inside(scene["position"]), inside(scene["target"]))
    assert bool(inside(scene["position"]).any()) and bool((~inside(scene["position"])).any())


def test_the_default_scene_draws_as_before():
    """No buildings: the sampler's draw is unchanged (the shipped results evaluate as they did)."""
    sc = DroneScenario()
    a = sample_scene(sc, 64, torch.Generator().manual_seed(3))
    b = sample_scene(sc.replace(buildings=()), 64, torch.Generator().manual_seed(3))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_unreachable_scenes_raise(monkeypatch):
    sc = city(max_sampling_rounds=2)
    monkeypatch.setattr(BuildingGraph, "waypoint",
                        lambda self, p, t: (t, torch.full(p.shape[:-1], math.inf)))
    with pytest.raises(SceneSamplingError, match="every drone can reach its target"):
        sample_scene(sc, 4, torch.Generator().manual_seed(0))


# ---------------------------------------------------------------------------------------- env
def test_touching_a_building_is_an_obstacle_contact():
    sc = city(n_obstacles=0)
    env = MultiDroneEnv(sc, num_envs=2, seed=0)
    env.reset()
    sim = env.sim
    sim.position = torch.tensor([[[0.3 - 0.09, 0.5], [1.2, 1.2], [3.3, 3.3]],
                                 [[0.3 - 0.11, 0.5], [1.2, 1.2], [3.3, 3.3]]])  # 0.09 / 0.11 off a face, r = 0.1
    sim.target = sim.target[:1].expand(2, -1, -1).clone()
    out = sim.evaluate()
    assert out["collision_obstacle"].tolist() == [[True, False, False], [False, False, False]]
    assert out["reward"][0, 0] < out["reward"][1, 0]


def test_observation_has_each_buildings_nearest_point():
    sc = city(n_obstacles=0)
    env = MultiDroneEnv(sc, num_envs=4, seed=2)
    td = env.reset()
    obs, p = td["agents", "observation"], td["agents", "position"]
    low, high = sc.building_bounds()
    nearest = torch.minimum(torch.maximum(p.unsqueeze(-2), low), high) - p.unsqueeze(-2)
    start = 2 + 2 * sc.dim  # after goal and own
    part = obs[..., start:start + sc.n_buildings * 3].reshape(4, 3, sc.n_buildings, 3)
    diag = sc.world_size * math.sqrt(2)
    assert torch.allclose(part[..., 2], nearest.norm(dim=-1) / diag, atol=1e-6)
    assert torch.allclose(part[..., :2].norm(dim=-1), nearest.norm(dim=-1) / sc.world_size, atol=1e-6)
    # the stand-alone encoder reads the same scene from the state keys
    enc = DroneObservationEncoder.from_scenario(sc)
    assert torch.allclose(enc(td.clone())["agents", "observation"], obs, atol=1e-6)


def test_paper_observation_with_buildings():
    sc = city(observation="paper")
    td = MultiDroneEnv(sc, num_envs=2, seed=0).reset()
    assert td["agents", "observation"].shape[-1] == sc.observation_size
    assert sc.observation_size == DroneScenario(n_drones=3, n_obstacles=1, observation="paper").observation_size + 6


def test_env_specs_and_pettingzoo_twin_with_buildings():
    from pettingzoo.test import parallel_api_test
    from torchrl.envs.utils import check_env_specs

    from safe_torchrl.envs import MultiDroneParallelEnv

    sc = city()
    check_env_specs(MultiDroneEnv(sc, num_envs=2, seed=0))
    parallel_api_test(MultiDroneParallelEnv(sc, seed=0), num_cycles=20)
    frame = MultiDroneParallelEnv(sc, seed=0, render_mode="rgb_array")
    frame.reset(seed=0)
    assert frame.render().shape[-1] == 3


# ---------------------------------------------------------------------------------------- shield and policies
def test_from_scenario_shields_the_exact_boxes():
    sc = city()
    layer = HOCBFSafetyLayer.from_scenario(sc)
    (boxes,) = [b for b in layer.barriers if isinstance(b, Boxes)]
    geo = boxes.geometry()
    low, high = sc.building_bounds(torch.float64)
    assert torch.allclose(geo["centre"] - geo["half_size"], low) and torch.allclose(geo["centre"] + geo["half_size"], high)
    with pytest.raises(ValueError, match="rows='discrete'"):
        HOCBFSafetyLayer.from_scenario(sc, rows="continuous")


def test_random_actions_behind_the_shield_never_touch_a_building():
    """Forward invariance with the exact boxes: full-box random pushes, 0 contacts and no slack."""
    sc = city(n_drones=4, max_steps=80)
    env = MultiDroneEnv(sc, num_envs=32, seed=5).append_transform(HOCBFSafetyTransform.from_scenario(sc))
    torch.manual_seed(5)
    rollout = env.rollout(80)
    info = rollout["next", "agents", "info"]
    assert not bool(info["collision_obstacle"].any()) and not bool(info["collision_team"].any())
    assert float(rollout["next", "agents", "shield", "slack"].max()) == 0.0


def test_the_route_follower_goes_round_buildings():
    """Behind the same shield, past a long wall, the routed follower brings every drone home; flying straight
    at the target, a drone whose target is behind the wall stays there."""
    sc = DroneScenario(n_drones=1, n_obstacles=0, world_size=3.4, max_steps=150, buildings=[[0.5, 1.4, 3.0, 1.7]])
    shield = HOCBFSafetyLayer.from_scenario(sc)
    routed = GoToTargetController.from_scenario(sc, route_radius=sc.route_radius)
    assert routed.route_graph is sc.building_graph()
    straight = GoToTargetController.from_scenario(sc)
    got = {name: evaluate(TensorDictSequential(p, shield), sc, episodes=48, seed=0)
           for name, p in (("routed", routed), ("straight", straight))}
    assert got["routed"]["collisions_per_drone"] == 0.0
    assert got["routed"]["success_rate"] >= 0.95 and got["straight"]["success_rate"] <= 0.8  # 1.0 and 0.69


def test_trajectories_record_buildings():
    sc = city(n_obstacles=0, max_steps=5)
    m = evaluate(GoToTargetController.from_scenario(sc, out_key=("agents", "action")), sc, episodes=2, seed=0,
                 record=True)
    tr = m["trajectories"]
    assert tr["buildings"].shape == (sc.n_buildings, 2, 2) and tr["h_building"].shape == (2, 6, 3, sc.n_buildings)
    assert np.all(tr["h_building_min"][:, 0] > 0)  # starts keep δ_b from every building


def test_swarm_encoder_refuses_buildings():
    from safe_torchrl.models import make_actor

    with pytest.raises(ValueError, match="does not see buildings"):
        make_actor(city(), encoder="swarm")


def test_the_citys_narrow_street_is_open_to_exact_boxes_and_closed_to_their_circles():
    """The city's 0.36 km avenue (recipes/experiment/city.yaml): a drone flown straight through a block of it
    behind the exact boxes gets through; behind the boxes' circumscribed circles it stops at the mouth."""
    from omegaconf import OmegaConf

    from safe_torchrl.envs.dynamics import integrate
    from safe_torchrl.safety import Discs

    cfg = OmegaConf.load(__file__.rsplit("/tests/", 1)[0] + "/recipes/experiment/city.yaml")
    sc = DroneScenario(**OmegaConf.to_container(cfg.env))
    low, high = sc.building_bounds(torch.float64)
    # the narrow street: two buildings side by side in x, 0.36 km apart
    gap = low[:, None, 0] - high[None, :, 0]  # [east, west]
    same_row = (low[:, None, 1] - low[None, :, 1]).abs() < 1e-9
    _, west = [int(i) for i in ((gap - 0.36).abs().lt(1e-9) & same_row).nonzero()[0]]
    centre, half = (low + high) / 2, (high - low) / 2
    x, y0, y1 = float(high[west, 0] + 0.18), float(low[west, 1] - 0.35), float(high[west, 1] + 0.35)
    circles = Discs(centre, radius=half.norm(dim=-1))
    plain = sc.replace(buildings=())
    controller = GoToTargetController.from_scenario(sc)
    start, target = torch.tensor([[[x, y0]]], dtype=torch.float64), torch.tensor([[[x, y1]]], dtype=torch.float64)
    reached = {}
    for name, layer in (("boxes", HOCBFSafetyLayer.from_scenario(sc)),
                        ("circles", HOCBFSafetyLayer.from_scenario(plain, barriers=[circles]))):
        p, v = start.clone(), torch.zeros_like(start)
        for _ in range(120):
            u = controller.action(p, v, target)
            u = layer.project(u, p, v, p[:, :0], p[:, :0, 0])["action"]
            p, v = integrate(p, v, u, sc.dt, sc.v_max)
            assert float(box_distance(p[0], low, high).min()) >= sc.drone_radius
        reached[name] = float((p - target).norm())
    assert reached["boxes"] < 0.05 and reached["circles"] > 0.5


def test_three_d_buildings_sample_route_and_shield():
    """3-D boxes: starts and targets clear of them with a way round, the route heads for a corner when one
    blocks the way, and random pushes behind the shield never touch one."""
    sc = DroneScenario(dim=3, n_drones=3, n_obstacles=1, world_size=3.0, max_steps=60,
                       buildings=[[1.0, 0.0, 0.0, 1.6, 3.0, 2.2], [2.2, 0.5, 0.0, 2.6, 1.5, 1.0]])
    scene = sample_scene(sc, 64, torch.Generator().manual_seed(4))
    low, high = sc.building_bounds()
    assert bool((box_distance(scene["position"], low, high, math.inf) > sc.building_safety_distance).all())
    way, length = sc.building_graph().waypoint(scene["position"], scene["target"])
    assert bool(torch.isfinite(length).all())
    blocked = ~segment_clear(scene["position"], scene["target"], low, high, sc.building_safety_distance)
    assert bool(blocked.any()) and not torch.equal(way[blocked], scene["target"][blocked])
    env = MultiDroneEnv(sc, num_envs=16, seed=4).append_transform(HOCBFSafetyTransform.from_scenario(sc))
    torch.manual_seed(4)
    info = env.rollout(60)["next", "agents", "info"]
    assert not bool(info["collision_obstacle"].any()) and not bool(info["collision_team"].any())
