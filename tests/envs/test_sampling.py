"""Scene sampling that scales: crowded scenes are drawn entity by entity, and every distance rule holds."""

import time

import pytest
import torch

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.envs.sampling import SceneSamplingError, sample_scene


def _off_diagonal_min(x):
    n = x.shape[-2]
    return float((torch.cdist(x, x) + torch.eye(n, dtype=x.dtype) * 1e9).min())


@pytest.mark.parametrize("dim, init", [(2, "safe"), (2, "unsafe"), (3, "safe")])
def test_a_swarm_scene_is_drawn_in_seconds_and_keeps_every_rule(dim, init):
    sc = DroneScenario(n_drones=64, n_obstacles=40, world_size=10.0, dim=dim, init=init, observation="paper")
    start = time.perf_counter()
    s = sample_scene(sc, 8, torch.Generator().manual_seed(0))
    assert time.perf_counter() - start < 30  # (the whole-scene sampler gave up after 200 rounds and 4 minutes)
    p, t, o = s["position"], s["target"], s["obstacle_position"]
    assert _off_diagonal_min(o) > 2 * sc.obstacle_radius
    assert float(torch.cdist(p, o).min()) > sc.obstacle_safety_distance
    assert float(torch.cdist(t, o).min()) > sc.obstacle_safety_distance
    assert _off_diagonal_min(t) > sc.team_safety_distance
    if init == "safe":
        assert _off_diagonal_min(p) > sc.team_safety_distance
    for x, edge in ((p, sc.drone_radius), (t, sc.drone_radius), (o, sc.obstacle_radius)):
        assert bool(((x >= edge) & (x <= sc.world_size - edge)).all())
    # and the same seed gives the same scenes
    again = sample_scene(sc, 8, torch.Generator().manual_seed(0))
    assert all(torch.equal(s[k], again[k]) for k in s)


def test_the_env_resets_a_swarm():
    env = MultiDroneEnv(DroneScenario(n_drones=64, n_obstacles=40, world_size=10.0, observation="paper"), num_envs=8,
                        seed=0)
    td = env.reset()
    assert td["agents", "position"].shape == (8, 64, 2) and not td["agents", "info", "collision_team"].any()


def test_a_scene_too_crowded_for_redrawing_still_fails_loudly():
    # passes the area check but cannot be packed: the drones' safety discs fill the square
    sc = DroneScenario(n_drones=80, n_obstacles=0, world_size=2.0, observation="paper", max_sampling_rounds=20)
    with pytest.raises(SceneSamplingError, match="redrawing the ones in conflict: the scene is too crowded"):
        sample_scene(sc, 2, torch.Generator().manual_seed(0))
