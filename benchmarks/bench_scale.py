"""Collection past one process, side by side in one run; and a sweep, sequential vs joblib.

    python benchmarks/bench_scale.py            # writes benchmarks/out/bench_scale.json
    python benchmarks/bench_scale.py --quick    # fewer batches and rounds, shorter sweep runs (same file)
    python benchmarks/bench_scale.py --out benchmarks/results/bench_scale.json   # refreshes the committed reference

Collection: the recipe's make_collector with the MADDPG-CBF exploration policy of the recipe's
default config (``bench_train.recipe_config``: its scene, networks, route assist and shield; the
HOCBF QP runs in the policy, so collection is CPU-bound), 32 envs × 100 steps per batch:
one process with 1 and with 2 torch threads, MultiSyncCollector with 1 and 2 worker processes
(1 thread each), MultiAsyncCollector with 2 (``collector.sync=false``: each worker keeps
collecting while the main process handles the other's batch), and the Ray backend with 2 remote
collectors on a local Ray instance. Frames/s is all frames over all time after the warm-up
(one batch; two for the asynchronous collector, one per worker); the policy weights are re-sent
every batch, as in training.

Sweep: the same 4 tiny training runs (+experiment=paper_sweep, 6400 frames each, in a temporary
sweep directory) on hydra's basic launcher (one after the other) and on the joblib launcher with 2
jobs.
"""

from __future__ import annotations

import argparse
import importlib.util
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
from torchrl.envs.utils import ExplorationType

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "out"  # git-ignored; the committed reference is in benchmarks/results/

from bench_train import recipe_config  # the config recipes/maddpg_cbf.py runs with
from safe_torchrl.training import build_actor, make_collector, make_scenario
from safe_torchrl.models import make_exploration_policy


def collection(workers: int, backend: str, threads: int, batches: int, num_envs: int = 32, sync: bool = True) -> dict:
    torch.set_num_threads(threads)
    cfg = recipe_config("seed=0", "device=cpu", "safety=hocbf", f"env.num_envs={num_envs}",
                        f"collector.num_workers={workers}", f"collector.backend={backend}",
                        "collector.ray_address=null", f"collector.sync={str(sync).lower()}")
    sc = make_scenario(cfg)
    fpb = num_envs * sc.max_steps
    cfg.collector.frames_per_batch = fpb
    torch.manual_seed(0)
    actor, _ = build_actor(cfg, sc)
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
    timed = times[1 if sync else workers:]  # after the warm-up: one batch, or one per asynchronous worker
    return {"workers": workers, "backend": backend, "threads": threads, "num_envs": num_envs, "sync": sync,
            "batches": len(timed), "frames_per_s": sum(n for _, n in timed) / sum(dt for dt, _ in timed),
            "frames_per_s_each_batch": [n / dt for dt, n in timed]}


def _spin(args) -> float:
    """Pure-Python arithmetic (no memory traffic, no torch), timed after a barrier."""
    n, barrier = args
    if barrier is not None:
        barrier.wait()
    t, x = time.perf_counter(), 0
    for i in range(n):
        x += i * i % 7
    return time.perf_counter() - t


def machine_ceiling(n: int = 20_000_000) -> float:
    """Throughput of 2 processes over 1 for work that shares nothing: what 2 workers can reach here.

    On a dedicated 2-core machine this is 2.0; on this shared VM it moves with the host's load.
    """
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        one = pool.map(_spin, [(n, None)])[0]
    with ctx.Manager() as manager, ctx.Pool(2) as pool:
        barrier = manager.Barrier(2)
        two = pool.map(_spin, [(n, barrier)] * 2)
    return 2 * one / max(two)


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
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(OUT / "bench_scale.json"),
                    help="default benchmarks/out/bench_scale.json; the reference: benchmarks/results/bench_scale.json")
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    batches = 3 if args.quick else 8
    load0 = os.getloadavg()
    # (workers, backend, threads, scenes, sync)
    settings = [(1, "local", 1, 32, True), (1, "local", 2, 32, True), (2, "local", 1, 32, True),
                (2, "local", 1, 32, False)]
    if importlib.util.find_spec("ray") is not None:
        settings.append((2, "ray", 1, 32, True))
    else:
        print("ray not installed: skipping the Ray backend (pip install -e '.[distributed]')")
    # 32 scenes is the recipe's default (each step is per-call-overhead bound); 512 and 2048 scenes
    # make each worker's step compute-bound, the setting where processes can add throughput on 2 cores
    settings += [(1, "local", 1, 512, True), (2, "local", 1, 512, True), (2, "local", 1, 512, False)]
    rows = []
    for w, b, th, ne, sync in settings:
        rows.append(collection(w, b, th, batches if ne == 32 else 4, ne, sync))  # big batches: 4 of them
        print(f"collected: envs={ne} workers={w} backend={b} threads={th} sync={sync}: "
              f"{rows[-1]['frames_per_s']:.0f} frames/s", flush=True)
    # 2048 scenes, the most compute-bound: 1 process, 2 sync and 2 async workers, interleaved
    # rounds (on a shared machine one round is one sample of the load), each beside the ceiling
    # this machine gives two processes that share nothing; the table shows the first round
    huge_rounds, ceilings = [], []
    for _ in range(1 if args.quick else 4):
        ceilings.append(machine_ceiling())
        huge_rounds.append([collection(w, "local", 1, 4, 2048, sync) for w, sync in ((1, True), (2, True), (2, False))])
        one, two, two_async = (r["frames_per_s"] for r in huge_rounds[-1])
        print(f"2048 scenes: 2 workers / 1 = {two / one:.2f} (sync), {two_async / one:.2f} (async); "
              f"2 processes sharing nothing: {ceilings[-1]:.2f}", flush=True)
    rows += huge_rounds[0]
    for r in rows:
        base = next(x for x in rows if x["num_envs"] == r["num_envs"] and x["workers"] == 1 and x["threads"] == 1)
        r["vs_one_worker_one_thread"] = r["frames_per_s"] / base["frames_per_s"]
    base = rows[0]["frames_per_s"]

    def pick(ne: int, sync: bool) -> float:  # frames/s of the local 2-worker row
        return next(r for r in rows if r["workers"] == 2 and r["backend"] == "local"
                    and r["num_envs"] == ne and r["sync"] == sync)["frames_per_s"]

    mp2 = pick(32, True)
    one512 = next(r for r in rows if r["num_envs"] == 512 and r["workers"] == 1)["frames_per_s"]
    sync_ratios = [two["frames_per_s"] / one["frames_per_s"] for one, two, _ in huge_rounds]
    async_ratios = [two["frames_per_s"] / one["frames_per_s"] for one, _, two in huge_rounds]
    frames = 3200 if args.quick else 6400
    walls = {name: sweep(name, frames) for name in ("basic", "joblib")}
    result = {
        "date": time.strftime("%Y-%m-%d %H:%M"), "torch": torch.__version__, "cpu": platform.processor(),
        "cpu_count": os.cpu_count(), "quick": args.quick, "load_average": load0, "collection": rows,
        "two_workers_vs_one": mp2 / base,
        "two_async_workers_vs_one": pick(32, False) / base,
        "two_workers_vs_one_512_envs": pick(512, True) / one512,
        "two_async_workers_vs_one_512_envs": pick(512, False) / one512,
        "two_workers_vs_one_2048_envs_rounds": sync_ratios,
        "two_workers_vs_one_2048_envs_median": statistics.median(sync_ratios),
        "two_async_workers_vs_one_2048_envs_rounds": async_ratios,
        "two_async_workers_vs_one_2048_envs_median": statistics.median(async_ratios),
        "machine_two_process_ceiling_rounds": ceilings,
        "machine_two_process_ceiling_median": statistics.median(ceilings),
        "ray_vs_multiprocess": (next((r["frames_per_s"] for r in rows if r["backend"] == "ray"), float("nan")) / mp2),
        "sweep": {"runs": 4, "frames_per_run": frames, "sequential_s": walls["basic"], "joblib_2_jobs_s": walls["joblib"],
                  "speedup": walls["basic"] / walls["joblib"]},
        "load_average_end": os.getloadavg(),
    }
    print("\n| collector | scenes | workers | threads/worker | frames/s | vs 1 worker, 1 thread |\n|---|---|---|---|---|---|")
    for r in rows:
        name = {"local": "Collector" if r["workers"] == 1 else "MultiSyncCollector" if r["sync"]
                else "MultiAsyncCollector", "ray": "RayCollector"}[r["backend"]]
        print(f"| {name} | {r['num_envs']} | {r['workers']} | {r['threads']} | {r['frames_per_s']:,.0f} "
              f"| {r['vs_one_worker_one_thread']:.2f}× |")
    s = result["sweep"]
    for name, ratios in (("MultiSyncCollector", sync_ratios), ("MultiAsyncCollector", async_ratios)):
        print(f"2 workers / 1 at 2048 scenes, {name}, every round: {', '.join(f'{x:.2f}' for x in ratios)}× "
              f"(median {statistics.median(ratios):.2f}×)")
    print(f"2 processes sharing nothing (pure-Python arithmetic), same rounds: "
          f"{', '.join(f'{x:.2f}' for x in ceilings)}× (median {statistics.median(ceilings):.2f}×)")
    print(f"\nsweep of {s['runs']} runs × {frames} frames: sequential {s['sequential_s']:.0f} s, "
          f"joblib 2 jobs {s['joblib_2_jobs_s']:.0f} s ({s['speedup']:.2f}×)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
