"""Collection past one process, side by side in one run; and a sweep, sequential vs joblib.

    python benchmarks/bench_scale.py            # writes benchmarks/results/bench_scale.json
    python benchmarks/bench_scale.py --quick

Collection: the recipe's make_collector with the MADDPG-CBF exploration policy (the HOCBF QP runs
in the policy, so collection is CPU-bound) on the default scene, 32 envs × 100 steps per batch:
one process with 1 and with 2 torch threads, MultiSyncCollector with 1 and 2 worker processes
(1 thread each), and the Ray backend with 2 remote collectors on a local Ray instance. Frames/s
is the median over batches after a warm-up batch; the policy weights are re-sent every batch, as
in training.

Sweep: the same 4 tiny training runs (+experiment=paper_sweep, 6400 frames each) on hydra's
basic launcher (one after the other) and on the joblib launcher with 2 jobs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch
from omegaconf import OmegaConf
from torchrl.envs.utils import ExplorationType

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

from common import make_collector  # noqa: E402
from safe_torchrl.envs import DroneScenario  # noqa: E402
from safe_torchrl.models import make_actor, make_exploration_policy  # noqa: E402


def collection(workers: int, backend: str, threads: int, batches: int, num_envs: int = 32) -> dict:
    torch.set_num_threads(threads)
    sc = DroneScenario(observation="extended")
    fpb = num_envs * sc.max_steps
    cfg = OmegaConf.create({"seed": 0, "device": "cpu", "safety": "hocbf", "env": {"num_envs": num_envs},
                            "collector": {"frames_per_batch": fpb, "num_workers": workers, "backend": backend,
                                          "ray_address": None}, "shield": {"poles": [0.2, 0.2]}})
    torch.manual_seed(0)
    actor, _ = make_actor(sc, "hocbf")
    policy, _ = make_exploration_policy(actor, sc)
    collector = make_collector(cfg, sc, policy, total_frames=fpb * (batches + 1),
                               exploration_type=ExplorationType.RANDOM, auto_register_policy_transforms=False)
    times, t = [], time.perf_counter()
    try:
        for data in collector:
            now = time.perf_counter()
            times.append((now - t, data.numel()))
            collector.update_policy_weights_()
            t = time.perf_counter()
    finally:
        collector.shutdown()
        if backend == "ray":
            import ray

            ray.shutdown()
    rates = [n / dt for dt, n in times[1:]]
    return {"workers": workers, "backend": backend, "threads": threads, "num_envs": num_envs, "batches": len(rates),
            "frames_per_s": statistics.median(rates), "frames_per_s_all": rates}


def sweep(launcher: str, frames: int) -> float:
    out = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    args = [sys.executable, str(ROOT / "recipes" / "maddpg_cbf.py"), "-m", "+experiment=paper_sweep",
            f"hydra.sweep.dir={out}", "safety=hocbf,none", "algorithm=maddpg,iddpg", "env.init=safe", "seed=0",
            f"collector.total_frames={frames}", "logger.backend=csv", "eval.episodes=20"]
    if launcher == "basic":
        args.append("launcher=sequential")
    env = {**os.environ, "WANDB_MODE": "offline", "HYDRA_FULL_ERROR": "1"}
    t = time.perf_counter()
    proc = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, env=env)
    wall = time.perf_counter() - t
    shutil.rmtree(out, ignore_errors=True)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-3000:])
    return wall


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_scale.json"))
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    batches = 3 if args.quick else 8
    load0 = os.getloadavg()
    settings = [(1, "local", 1, 32), (1, "local", 2, 32), (2, "local", 1, 32)]
    try:
        import ray  # noqa: F401

        settings.append((2, "ray", 1, 32))
    except ImportError:
        print("ray not installed: skipping the Ray backend (pip install -e '.[distributed]')")
    # 32 scenes is the recipe's default (each step is per-call-overhead bound); 512 and 2048 scenes
    # make each worker's step compute-bound, the setting where processes can add throughput on 2 cores
    settings += [(1, "local", 1, 512), (2, "local", 1, 512), (1, "local", 1, 2048), (2, "local", 1, 2048)]
    rows = []
    for w, b, th, ne in settings:
        rows.append(collection(w, b, th, batches if ne == 32 else 3, ne))  # big batches: 3 of them
        print(f"collected: envs={ne} workers={w} backend={b} threads={th}: {rows[-1]['frames_per_s']:.0f} frames/s",
              flush=True)
    # the compute-bound pair again, interleaved: on a shared machine one pair is one sample of the load
    repeats = []
    for _ in range(1 if args.quick else 3):
        one, two = (collection(w, "local", 1, 3, 2048)["frames_per_s"] for w in (1, 2))
        repeats.append(two / one)
        print(f"repeat, 2048 scenes: 2 workers / 1 = {repeats[-1]:.2f}", flush=True)
    for r in rows:
        base = next(x for x in rows if x["num_envs"] == r["num_envs"] and x["workers"] == 1 and x["threads"] == 1)
        r["vs_one_worker_one_thread"] = r["frames_per_s"] / base["frames_per_s"]
    base = rows[0]["frames_per_s"]
    mp2 = next(r for r in rows if r["workers"] == 2 and r["backend"] == "local" and r["num_envs"] == 32)["frames_per_s"]
    big = [r for r in rows if r["num_envs"] == 512]
    huge = [r for r in rows if r["num_envs"] == 2048]
    frames = 3200 if args.quick else 6400
    walls = {name: sweep(name, frames) for name in ("basic", "joblib")}
    result = {
        "date": time.strftime("%Y-%m-%d %H:%M"), "torch": torch.__version__, "cpu": platform.processor(),
        "cpu_count": os.cpu_count(), "quick": args.quick, "load_average": load0, "collection": rows,
        "two_workers_vs_one": mp2 / base,
        "two_workers_vs_one_512_envs": big[1]["frames_per_s"] / big[0]["frames_per_s"],
        "two_workers_vs_one_2048_envs": huge[1]["frames_per_s"] / huge[0]["frames_per_s"],
        "two_workers_vs_one_2048_envs_repeats": repeats,
        "two_workers_vs_one_2048_envs_median": statistics.median([huge[1]["frames_per_s"] / huge[0]["frames_per_s"]]
                                                                 + repeats),
        "ray_vs_multiprocess": (next((r["frames_per_s"] for r in rows if r["backend"] == "ray"), float("nan")) / mp2),
        "sweep": {"runs": 4, "frames_per_run": frames, "sequential_s": walls["basic"], "joblib_2_jobs_s": walls["joblib"],
                  "speedup": walls["basic"] / walls["joblib"]},
        "load_average_end": os.getloadavg(),
    }
    print("\n| collector | scenes | workers | threads/worker | frames/s | vs 1 worker, 1 thread |\n|---|---|---|---|---|---|")
    for r in rows:
        name = {"local": "Collector" if r["workers"] == 1 else "MultiSyncCollector", "ray": "RayCollector"}[r["backend"]]
        print(f"| {name} | {r['num_envs']} | {r['workers']} | {r['threads']} | {r['frames_per_s']:,.0f} "
              f"| {r['vs_one_worker_one_thread']:.2f}× |")
    s = result["sweep"]
    print(f"\n2 workers / 1 at 2048 scenes, every pair: "
          f"{', '.join(f'{x:.2f}' for x in [result['two_workers_vs_one_2048_envs']] + repeats)}× "
          f"(median {result['two_workers_vs_one_2048_envs_median']:.2f}×)")
    print(f"\nsweep of {s['runs']} runs × {frames} frames: sequential {s['sequential_s']:.0f} s, "
          f"joblib 2 jobs {s['joblib_2_jobs_s']:.0f} s ({s['speedup']:.2f}×)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
