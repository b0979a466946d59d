"""The multi-drone scene: parameters, physics, observation, TorchRL env and PettingZoo twin."""

from safe_torchrl.envs.scenario import DroneScenario
from safe_torchrl.envs.sampling import SceneSamplingError, sample_scene
from safe_torchrl.envs.frames import from_frame, heading_frame, to_frame
from safe_torchrl.envs.observation import DroneObservationEncoder, encode_observation, observation_size
from safe_torchrl.envs.simulator import DroneSimulator, SceneTooLargeError, estimate_reset_bytes
from safe_torchrl.envs.multi_drone_env import MultiDroneEnv

__all__ = [
    "DroneScenario",
    "SceneSamplingError",
    "sample_scene",
    "DroneObservationEncoder",
    "encode_observation",
    "observation_size",
    "heading_frame",
    "to_frame",
    "from_frame",
    "DroneSimulator",
    "SceneTooLargeError",
    "estimate_reset_bytes",
    "MultiDroneEnv",
    "MultiDroneParallelEnv",
]


def __getattr__(name):
    # The PettingZoo twin imports pettingzoo/gymnasium; load it only when asked for.
    if name == "MultiDroneParallelEnv":
        from safe_torchrl.envs.parallel_env import MultiDroneParallelEnv

        return MultiDroneParallelEnv
    raise AttributeError(name)
