"""TorchRL's collectors for a recipe config: one process, K worker processes, or K Ray actors."""

from __future__ import annotations

from omegaconf import DictConfig

from safe_torchrl.envs import DroneScenario
from safe_torchrl.training.builders import env_factory, make_env

__all__ = ["batch_frames", "make_collector"]


def batch_frames(cfg: DictConfig) -> int:
    """Frames in one collected batch: ``frames_per_batch``, or with ``collector.sync=false`` one worker's share."""
    return cfg.collector.frames_per_batch // (1 if cfg.collector.sync else cfg.collector.num_workers)


def make_collector(cfg: DictConfig, scenario: DroneScenario, policy, total_frames: int, seed_offset: int = 0,
                   **kwargs):
    """TorchRL's collector for ``cfg.collector``: one process, K worker processes, or K Ray actors.

    With K workers each collects ``env.num_envs / K`` parallel scenes (its own seed) per batch, so a
    batch has the same [env.num_envs, max_steps] shape as in one process; the policy's weights
    (and buffers, e.g. the annealed exploration σ) are sent to the workers after every update.
    ``collector.sync=false`` (local backend) uses TorchRL's MultiAsyncCollector instead: each
    worker keeps collecting while the learner updates, and every batch is one worker's
    [env.num_envs / K, max_steps] (``frames_per_batch / K`` frames); off-policy DDPG does not
    mind that a batch may come from weights one update old.
    The envs are :func:`make_env`'s training envs (their shield adds the config's ``intervention_penalty``).
    ``seed_offset`` moves the workers' scene streams (a resumed multi-worker run must not replay
    the scenes of its start; a one-process run restores its env generator exactly instead).
    """
    from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    k = cfg.collector.num_workers
    common = dict(frames_per_batch=cfg.collector.frames_per_batch, total_frames=total_frames,
                  reset_at_each_iter=True, **kwargs)
    if cfg.collector.backend == "local" and k == 1:
        return Collector(make_env(cfg, scenario, cfg.env.num_envs, cfg.seed, training=True), policy, **common)
    env_fns = [env_factory(cfg, scenario, cfg.env.num_envs // k, cfg.seed + 7919 * (i + 1) + seed_offset, training=True)
               for i in range(k)]
    if cfg.collector.backend == "local":
        # atomic: a worker copies each new set of weights between two policy calls, so no call reads
        # half an optimiser step (the asynchronous workers act while the learner updates)
        common.update(num_threads=1, num_sub_threads=1,
                      weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})
        if not cfg.collector.sync:
            common["frames_per_batch"] = batch_frames(cfg)
            return MultiAsyncCollector(env_fns, policy, **common)
        return MultiSyncCollector(env_fns, policy, cat_results=0, **common)
    from torchrl.collectors.distributed import RayCollector

    ray_init = {"address": cfg.collector.ray_address} if cfg.collector.ray_address else {"num_cpus": k}
    return RayCollector(env_fns, policy, collector_class=Collector, collector_kwargs=kwargs, num_collectors=k,
                        sync=True, ray_init_config=ray_init, remote_configs={"num_cpus": 1},
                        **{key: v for key, v in common.items() if key not in kwargs})
