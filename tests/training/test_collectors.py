"""Collection past one process: MultiSyncCollector workers and the Ray backend keep weights in sync."""

import os

import pytest
import torch
from omegaconf import OmegaConf
from torchrl.envs.utils import ExplorationType

from safe_torchrl.envs import DroneScenario
from safe_torchrl.models import KEYS, make_actor, make_exploration_policy

from safe_torchrl.training import make_collector

SC = DroneScenario(max_steps=10)


def _cfg(workers, backend="local", safety="hocbf", sync=True):
    return OmegaConf.create({
        "seed": 0, "device": "cpu", "safety": safety,
        "env": {"num_envs": 4},
        "collector": {"frames_per_batch": 40, "num_workers": workers, "backend": backend, "ray_address": None,
                      "sync": sync},
        "shield": {"poles": [0.2, 0.2]},
    })


def _check_weights_reach_the_workers(cfg):
    torch.manual_seed(0)
    actor, _ = make_actor(SC, "hocbf")
    policy, noise = make_exploration_policy(actor, SC, sigma_init=1.0, sigma_end=1.0)
    collector = make_collector(cfg, SC, policy, total_frames=120, exploration_type=ExplorationType.RANDOM,
                               auto_register_policy_transforms=False)
    try:
        it = iter(collector)
        first = next(it).reshape(-1, SC.max_steps)  # (Ray stacks its collectors' batches)
        assert first.batch_size == torch.Size([4, 10])  # the one-process shape
        # new weights and σ = 0 (a buffer) in this process only; after the sync the workers act
        # exactly as this process's deterministic actor does
        with torch.no_grad():
            for p in actor.parameters():
                p.mul_(3.0)  # larger, saturated nominal actions: the shield acts
        noise.sigma.fill_(0.0)
        collector.update_policy_weights_()
        data = next(it).reshape(-1, SC.max_steps)
        with torch.no_grad():
            ref = actor(data.select(*actor.in_keys).clone())
        torch.testing.assert_close(data[KEYS["nominal_action"]], ref[KEYS["nominal_action"]])
        torch.testing.assert_close(data[KEYS["action"]], ref[KEYS["action"]])
        assert float(data["agents", "shield", "intervention"].amax()) > 0  # the shield did act
        # every worker collects its own scenes
        starts = data["agents", "position"][:, 0]
        assert not torch.equal(starts[:2], starts[2:])
    finally:
        collector.shutdown()


@pytest.mark.parametrize("workers", [1, 2])
def test_collected_actions_are_what_the_learner_would_do(workers):
    # One process or two: the stored transitions carry the state the shield saw, so the layer run
    # again on them in the loss reproduces the executed safe action; weight/σ updates arrive.
    _check_weights_reach_the_workers(_cfg(workers))


def test_ray_backend_on_a_local_ray_instance():
    ray = pytest.importorskip("ray", reason="ray is an optional extra (pip install -e '.[distributed]')")
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    try:
        _check_weights_reach_the_workers(_cfg(2, backend="ray"))
    finally:
        ray.shutdown()


def test_asynchronous_workers_deliver_their_share_and_pick_up_new_weights():
    # collector.sync=false: each batch is one worker's [num_envs / K, steps] share of complete
    # episodes; a batch begun before a weight update may still carry the old weights, but a few
    # batches later every worker acts exactly as this process's deterministic actor does.
    torch.manual_seed(0)
    actor, _ = make_actor(SC, "hocbf")
    policy, noise = make_exploration_policy(actor, SC, sigma_init=1.0, sigma_end=1.0)
    collector = make_collector(_cfg(2, sync=False), SC, policy, total_frames=400,
                               exploration_type=ExplorationType.RANDOM, auto_register_policy_transforms=False)
    try:
        it = iter(collector)
        first = next(it)
        with torch.no_grad():
            for p in actor.parameters():
                p.mul_(3.0)  # larger, saturated nominal actions: the shield acts
        noise.sigma.fill_(0.0)
        collector.update_policy_weights_()
        shapes, matches, frames = [first.batch_size], [], first.numel()
        for data in it:
            shapes.append(data.batch_size)
            frames += data.numel()
            with torch.no_grad():
                ref = actor(data.select(*actor.in_keys).clone())
            matches.append(torch.allclose(data[KEYS["action"]], ref[KEYS["action"]], atol=1e-6))  # float32 noise
            collector.update_policy_weights_()
        assert set(shapes) == {torch.Size([2, 10])} and frames == 400
        assert all(matches[4:]) and len(matches[4:]) >= 10, str(matches)
    finally:
        collector.shutdown()
