"""Which deadlocks are left when the obstacles are routed round: a probe, not a product.

    python benchmarks/probe_deadlocks.py       # writes benchmarks/results/probe_deadlocks.json

Under the default shield, on the recipe's 100 test scenes (seed 1000), two hand-written
policies: the greedy GoToTargetController (straight at the target), and the same controller
steered along a *geodesic* distance field instead — the shortest distance to the target round
every obstacle's safety disc (plus ``--clearance``), relaxed on a 25 m grid once per scene — so
no drone ever pushes into an obstacle it could go round. Each with and without the shield's
deadlock escape. If the learned policy stalls because it is greedy about obstacles, the geodesic
rows show what is left once that is solved: the drones that block each other.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential

ROOT = Path(__file__).resolve().parents[1]

from bench_baseline import compare, write  # one evaluation table for both scripts
from safe_torchrl.baselines import GoToTargetController
from safe_torchrl.envs import DroneScenario
from safe_torchrl.safety import HOCBFSafetyLayer


class GeodesicGoToTarget(TensorDictModuleBase):
    """GoToTargetController's speed profile along −∇D, D the grid distance round the obstacles."""

    def __init__(self, scenario: DroneScenario, clearance: float, cell: float = 0.025, pad: float = 0.6):
        super().__init__()
        self.sc, self.clearance, self.cell = scenario, clearance, cell
        self.lo = -pad
        self.n = int(round((scenario.world_size + 2 * pad) / cell)) + 1
        xs = self.lo + cell * torch.arange(self.n, dtype=torch.float64)
        self.cells = torch.stack(torch.meshgrid(xs, xs, indexing="ij"), -1)  # [n, n, 2]
        self.greedy = GoToTargetController.from_scenario(scenario)
        self.in_keys = [("agents", "position"), ("agents", "velocity"), ("agents", "target"),
                        ("obstacles", "position"), ("obstacles", "radius")]
        self.out_keys = [("agents", "nominal_action")]
        self._scene, self._field = None, None

    def field(self, target, obstacles, radii) -> torch.Tensor:
        """D [B, N, n, n]: 8-neighbour shortest-path distance to each target, inf inside the discs."""
        sc, n = self.sc, self.n
        b, N, _ = target.shape
        delta = sc.drone_radius + radii + sc.barrier_margin + self.clearance
        blocked = ((self.cells[None, None] - obstacles[:, :, None, None]).norm(dim=-1) < delta[:, :, None, None]).any(1)
        D = torch.full((b, N, n, n), math.inf, dtype=torch.float64)
        idx = ((target - self.lo) / self.cell).round().long().clamp(0, n - 1)
        bi, ni = torch.meshgrid(torch.arange(b), torch.arange(N), indexing="ij")
        D[bi, ni, idx[..., 0], idx[..., 1]] = 0.0
        blocked = blocked[:, None].expand_as(D)
        steps = [(dx, dy, self.cell * math.hypot(dx, dy)) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]
        for _ in range(4 * n):  # Bellman–Ford sweeps until nothing changes
            P = F.pad(D, (1, 1, 1, 1), value=math.inf)
            new = D
            for dx, dy, c in steps:
                new = torch.minimum(new, P[..., 1 + dx:1 + dx + n, 1 + dy:1 + dy + n] + c)
            new = new.masked_fill(blocked, math.inf)
            if torch.equal(new, D):
                break
            D = new
        return D.clamp_max(1e3).float()

    def _at(self, D, p):
        b, N = p.shape[:2]
        g = (p - self.lo) / self.cell / (self.n - 1) * 2 - 1
        grid = torch.stack([g[..., 1], g[..., 0]], -1).reshape(b * N, 1, 1, 2)  # grid_sample: (column, row)
        return F.grid_sample(D.reshape(b * N, 1, self.n, self.n), grid, align_corners=True).reshape(b, N)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        p, v, t, o, r = (td.get(k) for k in self.in_keys)
        scene = torch.cat([t.flatten(1), o.flatten(1)], -1)
        if self._scene is None or self._scene.shape != scene.shape or not torch.equal(self._scene, scene):
            self._scene, self._field = scene.clone(), self.field(t.double(), o.double(), r.double())
        D, e = self._field, self.cell
        dx = torch.tensor([e, 0.0]), torch.tensor([0.0, e])
        grad = torch.stack([(self._at(D, p + s) - self._at(D, p - s)) / (2 * e) for s in dx], -1)
        direct = t - p
        dist = direct.norm(dim=-1, keepdim=True)
        # the last cells, and anywhere the grid gives no clear slope: straight at the target
        straight = (dist < 3 * e) | (grad.norm(dim=-1, keepdim=True) < 0.3)
        heading = torch.where(straight, direct, -grad)
        length = torch.where(straight, dist, self._at(D, p).unsqueeze(-1))
        aim = p + heading / heading.norm(dim=-1, keepdim=True).clamp_min(1e-12) * length
        td.set(self.out_keys[0], self.greedy.action(p, v, aim))
        return td


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--clearance", type=float, default=0.05, help="km kept beyond the safety discs by the routes")
    ap.add_argument("--escape", type=float, default=0.1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "probe_deadlocks.json"))
    args = ap.parse_args()
    sc = DroneScenario(observation="extended")
    policies = {}
    for name, nominal in (("greedy", GoToTargetController.from_scenario(sc)),
                          ("geodesic", GeodesicGoToTarget(sc, args.clearance))):
        for escape in (None, args.escape):
            label = name + ("" if escape is None else f" + escape {escape}")
            policies[label] = TensorDictSequential(nominal, HOCBFSafetyLayer.from_scenario(sc, escape_distance=escape))
    rows = compare(policies, sc, args.episodes, args.seed)
    write(rows, args.out, episodes=args.episodes, seed=args.seed, clearance=args.clearance, escape_distance=args.escape)


if __name__ == "__main__":
    main()
