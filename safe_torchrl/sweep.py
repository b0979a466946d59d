"""Collect a sweep of training runs into the paper's comparison table (``results/summary.json``).

A run directory is what ``recipes/maddpg_cbf.py`` writes: ``eval.json`` (final evaluation and
training accounting) and ``csv/scalars/<key>.csv`` (the training curves). Runs are grouped by
algorithm name — ``maddpg``, ``iddpg`` (no shield), ``maddpg_cbf``, ``iddpg_cbf`` (the
differentiable layer), ``maddpg_filter``, ``iddpg_filter`` (the shield in the env, gradient
stopped) — and by initialisation (``safe`` SI, ``unsafe`` UI).

Intervals: ``success_ci_low/high`` is the Wilson 95 % interval of the success count pooled over
every seed's test episodes (it treats the episodes as independent, so it says how well the
pooled rate is measured, not how much a new seed would vary); the spread over seeds is given
separately (``success_per_seed``, ``success_seed_std``).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from safe_torchrl.evaluation import wilson_interval

__all__ = ["ALGORITHM_NAMES", "INITS", "algorithm_name", "find_runs", "read_curve", "summarize", "paper_claims"]

#: the recipe's ``env.init`` values: SI (safe initialisation) and UI (unsafe)
INITS = ("safe", "unsafe")

#: (algorithm, safety) of the recipe -> name in the summary
ALGORITHM_NAMES = {
    ("maddpg", "none"): "maddpg",
    ("iddpg", "none"): "iddpg",
    ("maddpg", "hocbf"): "maddpg_cbf",
    ("iddpg", "hocbf"): "iddpg_cbf",
    ("maddpg", "filter"): "maddpg_filter",
    ("iddpg", "filter"): "iddpg_filter",
}


def algorithm_name(algorithm: str, safety: str) -> str:
    try:
        return ALGORITHM_NAMES[(algorithm, safety)]
    except KeyError:
        raise ValueError(f"unknown (algorithm, safety) = ({algorithm!r}, {safety!r})") from None


def find_runs(sweep_dir) -> Tuple[List[dict], List[Path]]:
    """(finished runs, unfinished run dirs) under ``sweep_dir`` (searched recursively).

    A finished run has an ``eval.json`` with ``completed: true``; each is returned as its
    ``eval.json`` dict plus ``name`` (see :data:`ALGORITHM_NAMES`) and ``dir``.
    """
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise FileNotFoundError(f"no sweep directory {sweep_dir}")
    done, pending = [], []
    for ckpt_dir in sorted(sweep_dir.rglob("checkpoints")):
        run = ckpt_dir.parent
        path = run / "eval.json"
        ev = json.loads(path.read_text()) if path.is_file() else None
        if ev is None or not ev.get("completed", False):
            pending.append(run)
            continue
        ev["name"] = algorithm_name(ev["algorithm"], ev["safety"])
        ev["dir"] = str(run)
        done.append(ev)
    return done, pending


def read_curve(run_dir, key: str) -> Tuple[np.ndarray, np.ndarray]:
    """(frames, values) of a logged scalar, e.g. ``"train/episode_reward_per_drone"``.

    A resumed run logs again the iterations after its last checkpoint; the last value logged at
    each frame count wins.
    """
    path = Path(run_dir) / "csv" / "scalars" / f"{key}.csv"
    if not path.is_file():
        raise FileNotFoundError(f"no logged scalar {key!r} in {run_dir} ({path} missing)")
    latest: Dict[int, float] = {}
    with path.open() as f:
        for row in csv.reader(f):
            if len(row) == 2:
                latest[int(float(row[0]))] = float(row[1])
    steps = np.array(sorted(latest), dtype=np.int64)
    return steps, np.array([latest[s] for s in steps], dtype=np.float64)


def _mean(values: List[Optional[float]]) -> Optional[float]:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def summarize(runs: List[dict]) -> dict:
    """``{name: {init: {...}}}`` over finished runs (see the module docstring for the intervals).

    Per (name, init): ``seeds``, ``episodes`` (pooled test episodes), ``success_rate`` with
    ``success_ci_low/high``, ``success_per_seed``, ``success_seed_std``,
    ``train_collisions_per_drone`` (mean over seeds; contact-steps per drone over the whole
    training) with ``train_collisions_per_seed``, ``test_collisions_per_drone``,
    ``reward_per_drone_mean``, ``slack_share`` (test, mean over seeds; None without a shield),
    ``frames`` and ``wall_time_s`` (mean per run).

    Examples:
        >>> runs = [dict(name="maddpg_cbf", init="safe", seed=s, episodes=100, success_rate=r,
        ...              train_collisions_per_drone=0.0, test_collisions_per_drone=0.0,
        ...              reward_per_drone_mean=1.0, slack_share=0.0, frames=10, wall_time_s=1.0)
        ...         for s, r in [(0, 0.9), (1, 0.8)]]
        >>> row = summarize(runs)["maddpg_cbf"]["safe"]
        >>> row["seeds"], row["episodes"], round(row["success_rate"], 3), round(row["success_ci_low"], 3)
        ([0, 1], 200, 0.85, 0.794)
    """
    groups: Dict[Tuple[str, str], List[dict]] = {}
    for r in runs:
        groups.setdefault((r["name"], r["init"]), []).append(r)
    out: dict = {}
    for (name, init), rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: r["seed"])
        episodes = [int(r["episodes"]) for r in rs]
        successes = [round(r["success_rate"] * e) for r, e in zip(rs, episodes)]
        low, high = wilson_interval(sum(successes), sum(episodes))
        per_seed = [r["success_rate"] for r in rs]
        out.setdefault(name, {})[init] = {
            "seeds": [r["seed"] for r in rs],
            "episodes": sum(episodes),
            "success_rate": sum(successes) / sum(episodes),
            "success_ci_low": low,
            "success_ci_high": high,
            "success_per_seed": per_seed,
            "success_seed_std": float(np.std(per_seed, ddof=1)) if len(rs) > 1 else None,
            "train_collisions_per_drone": _mean([r["train_collisions_per_drone"] for r in rs]),
            "train_collisions_per_seed": [r["train_collisions_per_drone"] for r in rs],
            "test_collisions_per_drone": _mean([r["test_collisions_per_drone"] for r in rs]),
            "reward_per_drone_mean": _mean([r["reward_per_drone_mean"] for r in rs]),
            "slack_share": _mean([r.get("slack_share") for r in rs]),
            "frames": _mean([r["frames"] for r in rs]),
            "wall_time_s": _mean([r["wall_time_s"] for r in rs]),
        }
    return out


def _ratio(a: Optional[float], b: Optional[float]) -> Optional[float]:
    if a is None or b is None:
        return None
    if b == 0:
        return 0.0 if a == 0 else math.inf
    return a / b


def paper_claims(summary: dict, init: str = "safe") -> List[dict]:
    """The paper's §5.2 claims next to what the summary measures (``holds`` None: not measured).

    Success claims are relative improvements, (ours − baseline) / baseline, as the paper states
    them; a claim "holds" when the measured improvement is positive and its sign is clear of the
    pooled Wilson intervals (the two intervals do not overlap) — a conservative reading.
    """
    row = lambda name: summary.get(name, {}).get(init)  # noqa: E731
    claims = []

    def collisions(ours: str, base: str) -> None:
        a, b = row(ours), row(base)
        ratio = None if a is None or b is None else _ratio(a["train_collisions_per_drone"], b["train_collisions_per_drone"])
        claims.append({
            "claim": f"{ours} cuts training collisions per drone to ≈1/800 of {base}",
            "paper": 1 / 800, "measured": ratio,
            "holds": None if ratio is None else bool(ratio <= 1 / 100),
        })

    def success(ours: str, base: str, paper: float) -> None:
        a, b = row(ours), row(base)
        if a is None or b is None:
            claims.append({"claim": f"{ours} succeeds ≈{paper:.0%} more often than {base}", "paper": paper,
                           "measured": None, "holds": None})
            return
        gain = _ratio(a["success_rate"] - b["success_rate"], b["success_rate"])
        clear = a["success_ci_low"] > b["success_ci_high"]
        claims.append({
            "claim": f"{ours} succeeds ≈{paper:.0%} more often than {base}", "paper": paper,
            "measured": gain, "measured_absolute": [b["success_rate"], a["success_rate"]],
            "holds": bool(clear),
        })

    collisions("maddpg_cbf", "maddpg")
    collisions("iddpg_cbf", "iddpg")
    success("maddpg_cbf", "maddpg", 0.43)
    success("iddpg_cbf", "iddpg", 0.35)
    success("maddpg_cbf", "iddpg_cbf", 0.11)
    for name in ("maddpg_cbf", "iddpg_cbf"):
        r = row(name)
        claims.append({
            "claim": f"{name}: no test collisions", "paper": 0.0,
            "measured": None if r is None else r["test_collisions_per_drone"],
            "holds": None if r is None else bool(r["test_collisions_per_drone"] == 0),
        })
    return claims
