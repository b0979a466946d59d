"""Scenes too large for memory, and numbers too large or too small for float32, are refused up front."""

import ctypes
import math
import re
import resource
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from safe_torchrl.envs import DroneScenario, DroneSimulator, MultiDroneEnv, sample_scene
from safe_torchrl.envs import sampling
from safe_torchrl.envs.simulator import SceneTooLargeError, estimate_reset_bytes

# (fields, the bad values, the quantity the message must name; None: the field itself)
BAD = [
    (("dt",), dict(dt=1e300), None),
    (("dt",), dict(dt=1e-300), None),
    (("world_size",), dict(world_size=1e308), None),
    (("v_max",), dict(v_max=1e300), None),
    (("u_max",), dict(u_max=1e300), None),
    (("drone_radius",), dict(drone_radius=1e-300), None),
    (("target_tolerance",), dict(target_tolerance=1e-300), None),
    (("barrier_margin",), dict(barrier_margin=1e-300), None),
    (("team_bonus",), dict(team_bonus=1e300), None),
    (("reward_weights",), dict(reward_weights=(1e39, 1, 1, 1, 1)), None),
    (("n_drones",), dict(n_drones=10**400), None),  # too large for a float: the packing check raised OverflowError
    (("max_steps",), dict(max_steps=2**31), None),
    (("dt",), dict(dt=1e-19), "0.5·dt²"),  # dt is a float32, its square underflows
    (("dt", "u_max"), dict(dt=1e-15, u_max=1e-25), "u_max·dt"),
    (("dt", "u_max"), dict(dt=1e-10, u_max=1e-19), "0.5·u_max·dt²"),
    (("dt", "v_max"), dict(v_max=1e30, dt=1e10), "v_max·dt"),
    (("dt", "v_max"), dict(v_max=1e-30, dt=1e-10), "v_max·dt"),
    (("v_max", "u_max"), dict(v_max=1e30, u_max=1e-10), "v_max/u_max"),
    (("v_max", "u_max"), dict(v_max=1e-30, u_max=1e10), "v_max/u_max"),
    (("v_max", "u_max"), dict(v_max=1e20), "v_max²/u_max"),
    (("v_max", "u_max"), dict(v_max=1e-20, u_max=1e10), "v_max²/u_max"),
    (("world_size",), dict(world_size=1e20), "dim·world_size²"),
    (("world_size",), dict(world_size=1e-20), "dim·world_size²"),
    (("world_size", "n_drones"), dict(world_size=1e15, dim=3), "world_size^dim/n_drones"),
    (("world_size", "n_drones"), dict(world_size=1e-19), "world_size^dim/n_drones"),
    (("drone_radius", "barrier_margin"), dict(drone_radius=1e-20, barrier_margin=0.0), "δ_t²"),
    (("drone_radius", "obstacle_radius", "barrier_margin"), dict(obstacle_radius=1e20), "δ_o²"),
    (("reward_weights", "team_bonus", "world_size", "max_steps"), dict(team_bonus=1e38),
     "max_steps·(β1·world diagonal"),
]


@pytest.mark.parametrize("fields, values, quantity", BAD, ids=[f"{i}-{'+'.join(f)}" for i, (f, _, _) in enumerate(BAD)])
def test_an_overflowing_or_vanishing_value_is_refused_naming_its_fields_and_range(fields, values, quantity):
    with pytest.raises(ValueError) as excinfo:
        DroneScenario(**values)
    message = str(excinfo.value)
    named = fields[0] if len(fields) == 1 else f"{', '.join(fields[:-1])} and {fields[-1]}"
    assert message.startswith(f"DroneScenario.{named} must "), message
    counts = fields[0] in ("n_drones", "max_steps")
    assert ("<= 2147483647" if counts else "3.4e+38") in message, message  # the allowed range
    if quantity is not None:
        assert f"keep {quantity}" in message and all(f"{f}=" in message for f in fields), message


def test_values_at_the_edge_of_float32_are_still_accepted():
    DroneScenario(dt=1e-6, u_max=1e-24, v_max=1e-22)
    DroneScenario(n_drones=1, n_obstacles=0, world_size=1e19, drone_radius=1e15, u_max=1e15, v_max=1e10, dt=1e-5)


def _status(key):
    """A /proc/self/status entry, bytes (Linux only)."""
    if not sys.platform.startswith("linux"):
        pytest.skip("memory is read from /proc")
    with open("/proc/self/status") as f:
        return int(re.search(key + r":\s+(\d+)", f.read()).group(1)) * 1024


def _peak_growth(fn):
    """fn's result and the peak growth of this process's resident memory while it ran, bytes.

    Linux's clear_refs resets the high-water mark; malloc_trim first hands freed heap back, so that
    memory fn reuses counts again."""
    ctypes.CDLL(None).malloc_trim(0)
    base = _status("VmRSS")
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    return fn(), _status("VmHWM") - base


@pytest.mark.parametrize("kw, b", [
    (dict(n_drones=256, n_obstacles=0, world_size=7.0), 8),  # crowded: every drone's nearest discs in its cluster
    (dict(n_drones=512, n_obstacles=8, world_size=60.0, observation="paper"), 4),
])
def test_the_estimate_covers_the_measured_peak(kw, b):
    sc = DroneScenario(**kw)
    MultiDroneEnv(DroneScenario(dim=sc.dim, observation=sc.observation), num_envs=2, seed=0).reset()  # lazy set-up
    _, peak = _peak_growth(lambda: MultiDroneEnv(sc, num_envs=b, seed=0).reset())
    assert peak > 32 * 2**20  # well above the estimate's 16 MiB floor, so the comparison means something
    estimate = estimate_reset_bytes(sc, b)
    assert estimate >= peak, f"estimate {estimate / 2**20:.1f} MiB < measured peak {peak / 2**20:.1f} MiB"


_SAMPLER_PEAK = """
import torch, test_scene_limits as t
from safe_torchrl.envs import DroneScenario, sample_scene
sc = DroneScenario(n_drones=800, n_obstacles=0, world_size=1e4)
sample_scene(DroneScenario(n_drones=8, n_obstacles=0, world_size=1e4), 1, torch.Generator().manual_seed(1))  # lazy set-up
print(t._peak_growth(lambda: sample_scene(sc, 1, torch.Generator().manual_seed(0)))[1])
"""


def test_the_sampler_works_in_blocks():
    sc = DroneScenario(n_drones=800, n_obstacles=0, world_size=1e4)  # whole scenes: 32 proposals of 800 x 800
    # measured in a fresh interpreter: what earlier tests left in this process's heap moves the high-water mark
    out = subprocess.run([sys.executable, "-c", _SAMPLER_PEAK], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).parent)
    peak = int(out.stdout.split()[-1])
    # unsplit, the proposals' distances and masks would take 32 * 800² * 9 bytes = 184 MB
    assert peak < 96 * 2**20 and peak <= sampling.sampling_bytes(sc, 1), peak


@pytest.mark.parametrize("observation", ["route", "paper"])
def test_twenty_thousand_drones_are_refused_before_allocating(observation):
    sc = DroneScenario(n_drones=20000, n_obstacles=0, world_size=1e4, observation=observation)
    # with 1 GiB of address space to spare, building the scene (tens of GiB) would fail instead of refusing
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (_status("VmSize") + 2**30, hard))
    try:
        excinfo, peak = _peak_growth(lambda: pytest.raises(SceneTooLargeError, MultiDroneEnv, sc))
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    message = str(excinfo.value)
    assert message.startswith(f"1 scene(s) of 20000 drones and 0 obstacles (dim=2, observation={observation!r}) "
                              "would need about "), message
    assert "bytes) to reset, over the bound of 8 GiB (8.59e+09 bytes)" in message
    need = float(re.search(r"\(([0-9.e+]+) bytes\) to reset", message).group(1))
    assert math.isclose(need, estimate_reset_bytes(sc, 1), rel_tol=1e-2) and need > 8 * 2**30
    assert peak < 16 * 2**20


def test_normal_scenes_are_accepted():
    MultiDroneEnv(DroneScenario(), num_envs=64, seed=0).reset()
    MultiDroneEnv(DroneScenario(n_drones=256, n_obstacles=0, world_size=40.0), num_envs=1, seed=0)
    # the benchmarks' largest scenes stay within the default bound too (estimates only: nothing allocated)
    swarm = lambda n, **kw: DroneScenario(n_drones=n, n_obstacles=round(0.625 * n),  # noqa: E731
                                          world_size=10.0 * math.sqrt(n / 64), **kw)
    assert estimate_reset_bytes(swarm(128), 8) < 8 * 2**30  # bench_env's route scenes
    assert estimate_reset_bytes(swarm(256, observation="paper"), 8) < 8 * 2**30  # bench_swarm_shield


def test_the_bound_is_set_by_keyword_or_environment_variable(monkeypatch):
    with pytest.raises(SceneTooLargeError, match=r"over the bound of 977 KiB \(1e\+06 bytes\).*memory_limit_bytes="):
        MultiDroneEnv(DroneScenario(), memory_limit_bytes=1e6)
    monkeypatch.setenv("SAFE_TORCHRL_MAX_BYTES", "1e6")
    with pytest.raises(SceneTooLargeError, match="over the bound of 977 KiB"):
        DroneSimulator(DroneScenario(), 1)
    DroneSimulator(DroneScenario(), 1, memory_limit_bytes=math.inf)  # the keyword wins
    monkeypatch.setenv("SAFE_TORCHRL_MAX_BYTES", "lots")
    with pytest.raises(ValueError, match="SAFE_TORCHRL_MAX_BYTES must be a number of bytes, got 'lots'"):
        DroneSimulator(DroneScenario(), 1)
    monkeypatch.delenv("SAFE_TORCHRL_MAX_BYTES")
    with pytest.raises(ValueError, match="memory_limit_bytes must be a number of bytes > 0"):
        MultiDroneEnv(DroneScenario(), memory_limit_bytes=0)


@pytest.mark.parametrize("kw, b", [
    (dict(), 16),  # whole scenes
    (dict(n_drones=6, n_obstacles=4), 16),
    (dict(n_drones=30, n_obstacles=4, world_size=30.0, dim=3), 2),  # > 25 drones: cdist's matrix-product kernel
    (dict(n_drones=80, n_obstacles=5, world_size=5.0), 2),  # entity by entity
])
def test_splitting_the_distance_work_draws_the_same_scene(monkeypatch, kw, b):
    sc = DroneScenario(**kw)
    whole = sample_scene(sc, b, torch.Generator().manual_seed(3))
    monkeypatch.setattr(sampling, "BLOCK_BYTES", 4096)  # blocks of 8 to 22 rows, a proposal or two at a time
    split = sample_scene(sc, b, torch.Generator().manual_seed(3))
    assert all(torch.equal(whole[k], split[k]) for k in whole)
