"""The PettingZoo twin: API conformance, TorchRL wrapping, equivalence with MultiDroneEnv, render."""

import numpy as np
import pytest
import torch
from pettingzoo.test import api_test, parallel_api_test
from pettingzoo.utils.conversions import parallel_to_aec
from torchrl.envs import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from safe_torchrl.envs import DroneScenario, MultiDroneEnv, MultiDroneParallelEnv

SCENES = [DroneScenario(observation="paper"), DroneScenario(n_drones=4, n_obstacles=3, dim=3, observation="paper")]
ROUTE = [sc.replace(observation="route") for sc in SCENES]


@pytest.mark.parametrize("sc", SCENES + ROUTE, ids=["2d", "3d", "2d-route", "3d-route"])
def test_parallel_api(sc):
    parallel_api_test(MultiDroneParallelEnv(sc, seed=0), num_cycles=150)


@pytest.mark.filterwarnings("ignore:Agent's m")  # unbounded observation Box is intended
def test_aec_api():
    api_test(parallel_to_aec(MultiDroneParallelEnv(seed=0)), num_cycles=50)


@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested")
def test_pettingzoo_wrapper_specs():
    env = PettingZooWrapper(MultiDroneParallelEnv(seed=0), return_state=True, use_mask=False)
    check_env_specs(env)


@pytest.mark.parametrize("sc", SCENES, ids=["2d", "3d"])
def test_twin_follows_the_same_trajectory(sc):
    sc = sc.replace(max_steps=60)
    seed = 123
    env = MultiDroneEnv(sc, num_envs=1, seed=seed)
    pz = MultiDroneParallelEnv(sc, seed=seed)
    rng = np.random.default_rng(0)
    for episode in range(3):
        td = env.reset()
        obs, _ = pz.reset()
        for t in range(sc.max_steps):
            ref = td["agents", "observation"][0].numpy()
            np.testing.assert_array_equal(np.stack([obs[a] for a in pz.possible_agents]), ref)
            u = rng.uniform(-sc.u_max, sc.u_max, size=(sc.n_drones, sc.dim)).astype(np.float32)
            td["agents", "action"] = torch.as_tensor(u)[None]
            td = env.step(td)
            obs, rew, term, trunc, infos = pz.step({a: u[i] for i, a in enumerate(pz.possible_agents)})
            nxt = td["next"]
            np.testing.assert_array_equal(np.array([rew[a] for a in pz.possible_agents], np.float32), nxt["agents", "reward"][0, :, 0].numpy())
            assert [trunc[a] for a in pz.possible_agents] == nxt["agents", "truncated"][0, :, 0].tolist()
            assert [infos[a]["collision_team"] for a in pz.possible_agents] == nxt["agents", "info", "collision_team"][0, :, 0].tolist()
            td = nxt
        assert pz.agents == []


def test_twin_reset_seed_and_bad_actions():
    pz = MultiDroneParallelEnv(seed=0)
    a, _ = pz.reset(seed=5)
    b, _ = pz.reset(seed=5)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    env = MultiDroneEnv(num_envs=1, seed=0)
    env.set_seed(5)
    np.testing.assert_array_equal(env.reset()["agents", "observation"][0, 0].numpy(), a["drone_0"])
    with pytest.raises(ValueError, match="missing"):
        pz.step({"drone_0": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="shape"):
        pz.step({ag: np.zeros(3, np.float32) for ag in pz.agents})
    before = pz.sim.position.clone()
    with pytest.raises(ValueError, match="NaN"):
        pz.step({ag: np.full(2, np.nan, np.float32) for ag in pz.agents})
    assert torch.equal(before, pz.sim.position)


@pytest.mark.parametrize("sc", SCENES, ids=["2d", "3d"])
def test_render_rgb_array(sc):
    pz = MultiDroneParallelEnv(sc, seed=0, render_mode="rgb_array")
    pz.reset()
    for _ in range(5):
        pz.step({a: pz.action_space(a).sample() for a in pz.agents})
    img = pz.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[-1] == 3
    assert img.std() > 0  # something was drawn
    assert MultiDroneParallelEnv(seed=0).render() is None
    with pytest.raises(ValueError, match="render_mode"):
        MultiDroneParallelEnv(render_mode="human")
