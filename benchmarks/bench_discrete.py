"""The shield in discrete time: contacts, slack and clearance over a grid of periods, poles and brakes.

    python benchmarks/bench_discrete.py            # writes benchmarks/out/bench_discrete.json
    python benchmarks/bench_discrete.py --quick    # 8 scenes per cell, continuous rows only on one period
    python benchmarks/bench_discrete.py --out benchmarks/results/bench_discrete.json   # the committed reference
    python benchmarks/bench_discrete.py --large 300 --out benchmarks/results/bench_discrete_large.json
    python benchmarks/bench_discrete.py --bodies 128 --out benchmarks/results/bench_discrete_bodies.json

``--large K``: instead, K random configurations in large worlds at margin 0 (20-1,000 km, drones of
0.5-10 m, speeds that cross a good part of the world in an episode, each with one of the three
nominals), where the simulator's float32 rounding at the drones' coordinates exceeds a guard
relative to the safety distance: the default rows, and beside them the same rows with the
rounding term of their guard removed (``rounding_bound`` at 0: the guard before it existed).

``--bodies K``: instead, K random configurations of the bodies beyond discs
(``safe_torchrl.safety.bodies``): rotated boxes and 3-D boxes, convex polygons, segments (capsules)
and half-spaces, a random mix of them in each, 2-D and 3-D, 3 or 8 drones with one radius or mixed
radii, dt up to 2 s, margin 0, each with one nominal (random at twice the box, full thrust at each
drone's target across the world, or at the nearest body). The state is the env's float32 step
(``integrate``); the starts are safe, at rest. Contacts are counted from each body's exact point
distance (``Barrier.distance``): a sampled centre nearer a body than its drone's radius, or two
drones nearer than the sum of their radii. Half the configurations add three movers (``Movers``:
discs of 0.05-0.15 km that nothing shields), drawn from a generator of their own (so the other
configurations are those of a run without movers), each moving at its declared bounds (speed
0.2-0.6 × v_max, acceleration 0.2-0.6 × u_max: slower than the drones): either random (full acceleration in a random
direction) or adversarial (full acceleration at the nearest drone), the speed clamped at its
bound, every step's displacement within the bound ρ the rows assume. Contacts with a mover are
counted at the sampled positions of both. Beside every contact-step, the ones no shield involved
had given up on: a drone's contact with a body where its shield never needed slack (nor failed to
certify) before, or two such drones' contact with each other.

Margin 0 (the paper has none), from the env's safe starts, with nominal actions random (2× the
box) or adversarial (5× thrust at the nearest obstacle / at the swarm's centre). The grid:
dt ∈ {0.25, 0.5, 1, 2} s × poles ∈ {0.2, 0.4, 1} /s × u_max ∈ {0.02, 0.005} km/s² × scenes
(2-D 3 drones / 2 obstacles, 2-D and 3-D 8 drones / 6 obstacles in a 3 km world) × nominal.
Each cell runs the discrete-time rows (the default) at margin 0, and the paper's continuous-time
rows at margin 0 and at the scene's default 0.05 km, side by side on the same scenes (a
continuous-time cell whose margin is below what a head-on approach needs is refused at
construction and counted as such). Measured per cell: agent-steps, contact-steps (teammate or obstacle),
contact-steps while the shield read healthy (slack 0 and certified), the share of agent-steps
whose QP needed slack, uncertified QPs, the smallest sampled clearance (centre distance minus
contact distance, km) and the smallest clearance between samples (the held action's path at
16 points per step) beside its bound −√d·u_max·dt²/8.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import platform
import time
from pathlib import Path

import torch
from tqdm import tqdm

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.envs.dynamics import integrate
from safe_torchrl.safety import (Boxes, HalfSpaces, HOCBFSafetyLayer, HOCBFSafetyTransform, Movers, Polygons, Segments,
                                 discrete)
from safe_torchrl.testing.invariance import POLICIES

DTS = (0.25, 0.5, 1.0, 2.0)
POLES = (0.2, 0.4, 1.0)
U_MAX = (0.02, 0.005)
SCENES = {
    "2d_n3_m2": dict(),
    "2d_n8_m6": dict(n_drones=8, n_obstacles=6, world_size=3.0),
    "3d_n8_m6": dict(n_drones=8, n_obstacles=6, world_size=3.0, dim=3),
}
#: (rows, margin km): the discrete rows at margin 0, the paper's continuous rows at 0 and at the scene's default 0.05
ROWS = {"discrete": ("discrete", 0.0), "continuous": ("continuous", 0.0), "continuous, margin 0.05": ("continuous", 0.05)}
OUT = Path(__file__).resolve().parent / "out"


def clearances(td, sc: DroneScenario, substeps: int = 16):
    """(sampled, between samples) smallest clearance over the rollout, km."""
    p, v = td["agents", "position"], td["agents", "velocity"]  # [B, T, N, d]
    u = td["next", "agents", "safe_action"]
    o, R = td["obstacles", "position"], td["obstacles", "radius"]  # [B, T, M, d], [B, T, M]
    out = []
    for s in ((1.0,), torch.linspace(0, 1, substeps + 1)[1:].tolist()):
        worst = math.inf
        for frac in s:
            t = frac * sc.dt
            q = p + v * t + 0.5 * t * t * u
            team = (q.unsqueeze(-2) - q.unsqueeze(-3)).norm(dim=-1)
            n = q.shape[-2]
            team = team + torch.eye(n) * 1e9
            worst = min(worst, float(team.min()) - 2 * sc.drone_radius)
            if o.shape[-2]:
                obs = (q.unsqueeze(-2) - o.unsqueeze(-3)).norm(dim=-1) - R.unsqueeze(-2) - sc.drone_radius
                worst = min(worst, float(obs.min()))
        out.append(worst)
    return out


def _draw_large(g: torch.Generator):
    """One random large-world configuration: (DroneScenario kwargs, pole, nominal)."""
    uniform = lambda a, b: a + (b - a) * float(torch.rand((), generator=g))  # noqa: E731
    log_uniform = lambda a, b: math.exp(uniform(math.log(a), math.log(b)))  # noqa: E731
    world, steps, dt = log_uniform(20.0, 1000.0), 150, DTS[int(uniform(0, len(DTS)))]
    v_max = world / (steps * dt) * uniform(0.3, 1.0)  # crosses a good part of the world in an episode
    drone_radius = log_uniform(0.0005, 0.01)
    scene = dict(n_drones=int(uniform(3, 17)), n_obstacles=int(uniform(1, 7)), dim=2 if uniform(0, 1) < 0.6 else 3,
                 world_size=world, drone_radius=drone_radius, obstacle_radius=log_uniform(0.001, 0.02) * world ** 0.5,
                 barrier_margin=0.0, dt=dt, v_max=v_max, u_max=v_max / (dt * uniform(2, 20)), max_steps=steps,
                 target_tolerance=drone_radius, observation="paper")
    return scene, POLES[int(uniform(0, len(POLES)))], list(POLICIES)[int(uniform(0, len(POLICIES)))]


def _rollout(sc: DroneScenario, pole: float, policy: str, envs: int, seed: int, kind: str = "discrete"):
    shield = HOCBFSafetyTransform.from_scenario(sc, rows=kind, poles=(pole, pole), escape_distance=None,
                                                differentiable=False)
    env = MultiDroneEnv(sc, num_envs=envs, seed=seed).append_transform(shield)
    with torch.no_grad():
        td = env.rollout(sc.max_steps, POLICIES[policy](sc))
    info, shield = td["next", "agents", "info"], td["next", "agents", "shield"]
    contact = (info["collision_team"] | info["collision_obstacle"]).squeeze(-1)
    slack = shield["slack"].squeeze(-1) > 0
    healthy = ~slack & shield["qp_ok"].squeeze(-1)
    return td, {"agent_steps": contact.numel(), "contact_steps": int(contact.sum()),
                "contact_steps_healthy": int((contact & healthy).sum()), "slack_steps": int(slack.sum()),
                "qp_not_ok": int((~shield["qp_ok"]).sum())}


def large_worlds(configs: int, envs: int, seed: int, out: str) -> None:
    """The ``--large`` grid (module docstring)."""
    g = torch.Generator().manual_seed(seed)
    rounding_bound = discrete.rounding_bound
    no_rounding = lambda position, *a, **k: position.new_zeros(position.shape[:-1])  # noqa: E731
    rows, start_all = [], time.perf_counter()
    for k in tqdm(range(configs), desc="configurations"):
        scene, pole, policy = _draw_large(g)
        sc = DroneScenario(**scene)
        row = {"config": k, **scene, "poles": pole, "policy": policy}
        for name, bound in (("default", rounding_bound), ("no rounding term", no_rounding)):
            discrete.rounding_bound = bound
            try:
                td, counts = _rollout(sc, pole, policy, envs, seed + k)
            finally:
                discrete.rounding_bound = rounding_bound
            row[name] = {**counts, "min_clearance": clearances(td, sc)[0]}
        rows.append(row)
    print("\n| rows | world (km) | configurations | agent-steps | contact-steps | of them healthy | agent-steps with "
          "slack | configurations with a contact or slack | smallest clearance (m) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    summary = {}
    bands = ((20, 50), (50, 150), (150, 400), (400, 1000))
    for name in ("default", "no rounding term"):
        for lo, hi in (*bands, (20, 1000)):
            sel = [r for r in rows if lo <= r["world_size"] < hi or (hi == 1000 and r["world_size"] == hi)]
            if not sel:
                continue
            cells = [r[name] for r in sel]
            s = summary.setdefault(name, {})[f"{lo}-{hi}"] = {
                "configurations": len(sel), **{key: sum(c[key] for c in cells) for key in (
                    "agent_steps", "contact_steps", "contact_steps_healthy", "slack_steps", "qp_not_ok")},
                "configurations_bad": sum(c["contact_steps"] > 0 or c["slack_steps"] > 0 for c in cells),
                "min_clearance": min(c["min_clearance"] for c in cells)}
            label = f"**{lo}-{hi}**" if (lo, hi) == (20, 1000) else f"{lo}-{hi}"
            print(f"| {name} | {label} | {s['configurations']} | {s['agent_steps']:,} | {s['contact_steps']:,} | "
                  f"{s['contact_steps_healthy']:,} | {s['slack_steps']:,} | {s['configurations_bad']} | "
                  f"{s['min_clearance'] * 1e3:+.2f} |")
    result = {"benchmark": "bench_discrete --large", "configurations": configs, "envs": envs, "seed": seed,
              "torch": torch.__version__, "cpu": platform.processor() or platform.machine(),
              "seconds": time.perf_counter() - start_all, "summary": summary, "rows": rows}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


def _draw_bodies(g: torch.Generator, d: int) -> list:
    """A random mix (at least one kind) of boxes, polygons (2-D), segments and half-spaces in a 3 km world, 3 of each."""
    rand = lambda *shape: torch.rand(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    k, kinds = 3, []
    while not kinds:
        if float(rand(())) < 0.6:
            q, _ = torch.linalg.qr(torch.randn(k, d, d, generator=g, dtype=torch.float64))
            kinds.append(Boxes(3 * rand(k, d), 0.05 + 0.3 * rand(k, d), rotation=q, radius=0.05 * rand(k)))
        if d == 2 and float(rand(())) < 0.5:
            angle = (2 * math.pi * rand(k, 6)).sort(-1).values
            axes = 0.1 + 0.3 * rand(k, 1, 2)
            vertices = torch.stack([angle.cos(), angle.sin()], -1) * axes + 3 * rand(k, 1, 2)
            kinds.append(Polygons(vertices, radius=0.03 * rand(k)))
        if float(rand(())) < 0.5:
            a = 3 * rand(k, d)
            kinds.append(Segments(a, a + 0.8 * (2 * rand(k, d) - 1), radius=0.03 * rand(k)))
        if float(rand(())) < 0.4:
            normal = torch.randn(k, d, generator=g, dtype=torch.float64)
            normal = normal / normal.norm(dim=-1, keepdim=True)
            # each plane 1.4-1.8 km from the world's centre: the forbidden side clips a corner or an edge
            kinds.append(HalfSpaces(normal, (normal * 1.5).sum(-1) - (1.4 + 0.4 * rand(k))))
    return kinds


def _body_gaps(position, kinds, geometries, radii, pairs=False):
    """[B, N]: each drone's smallest distance to a body less its own radius, and to a teammate less r_i + r_j
    (``pairs``: the two apart, the bodies' [B, N] and the teammates' [B, N, N], +1e9 on the diagonal)."""
    p = position.to(torch.float64)
    gap = torch.stack([b.distance(p, geo).amin(-1) for b, geo in zip(kinds, geometries)]).amin(0) - radii
    team = (p.unsqueeze(-2) - p.unsqueeze(-3)).norm(dim=-1) - (radii.unsqueeze(-1) + radii)
    team = team + 1e9 * torch.eye(p.shape[-2], dtype=p.dtype)
    return (gap, team) if pairs else torch.minimum(gap, team.amin(-1))


def _clear_starts(envs, d, radii, kinds, geometries, g, others=None):
    """[envs, K, d] positions in the 3 km world, one body of radius radii[j] at a time, each clear of every
    body (``kinds``) and of the earlier ones; with ``others`` (positions [envs, L, d], radii [L]) of those instead."""
    out = torch.empty(envs, len(radii), d, dtype=torch.float64)
    for i in range(len(radii)):
        todo = torch.ones(envs, dtype=torch.bool)
        for _ in range(2000):
            cand = 3 * torch.rand(envs, 1, d, generator=g, dtype=torch.float64)
            near = torch.stack([b.distance(cand, geo).amin(-1) for b, geo in zip(kinds, geometries)]).amin(0)[:, 0]
            ok = near > radii[i] * 1.001 + 1e-6
            fixed, fixed_radii = others if others is not None else (out[:, :i], radii[:i])
            if fixed.shape[1]:
                ok &= ((cand - fixed).norm(dim=-1) > (fixed_radii + radii[i]) * 1.001 + 1e-6).all(-1)
            take = ok & todo
            out[take, i] = cand[take, 0]
            todo &= ~take
            if not bool(todo.any()):
                break
        assert not bool(todo.any()), "could not draw a safe start"
    return out


def _move(centre, velocity, drones, speed, accel, dt, mode, g):
    """One step of the movers at their bounds: random or at the nearest drone; (centre, velocity) [B, K, d]."""
    if mode == "adversarial":
        near = (drones.unsqueeze(-3) - centre.unsqueeze(-2)).norm(dim=-1).argmin(-1)  # [B, K]
        aim = drones.gather(-2, near.unsqueeze(-1).expand(*near.shape, drones.shape[-1])) - centre
    else:
        aim = torch.randn(centre.shape, generator=g, dtype=centre.dtype)
    a = accel * aim / aim.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    step = velocity * dt + 0.5 * a * dt * dt
    bound = (velocity.norm(dim=-1, keepdim=True) * dt + 0.5 * accel * dt * dt).clamp(max=speed * dt)
    step = step * (bound / step.norm(dim=-1, keepdim=True).clamp_min(1e-12)).clamp(max=1.0)
    velocity = velocity + a * dt
    velocity = velocity * (speed / velocity.norm(dim=-1, keepdim=True).clamp_min(speed))
    return centre + step, velocity


def bodies(configs: int, envs: int, steps: int, seed: int, out: str) -> None:
    """The ``--bodies`` grid (module docstring)."""
    g = torch.Generator().manual_seed(seed)
    g_movers = torch.Generator().manual_seed(seed + 1)  # movers from their own stream: the rest draws as without them
    pick = lambda options: options[int(torch.randint(len(options), (), generator=g))]  # noqa: E731
    rows, start_all = [], time.perf_counter()
    for k in tqdm(range(configs), desc="configurations"):
        d, n, dt, pole, u_max = pick((2, 3)), pick((3, 8)), pick(DTS), pick(POLES), pick(U_MAX)
        nominal = pick(("random", "at_target", "at_nearest_body"))
        mixed = bool(torch.rand((), generator=g) < 0.5)
        sc = DroneScenario(dim=d, n_drones=n, n_obstacles=0, world_size=3.0, barrier_margin=0.0, dt=dt, u_max=u_max,
                           max_steps=steps, observation="paper")
        radii = (0.02 + 0.08 * torch.rand(n, generator=g, dtype=torch.float64)) if mixed \
            else torch.full((n,), sc.drone_radius, dtype=torch.float64)
        kinds = _draw_bodies(g, d)
        rand_m = lambda *shape: torch.rand(*shape, generator=g_movers, dtype=torch.float64)  # noqa: E731
        movers = None
        if float(rand_m(())) < 0.5:
            movers = dict(radius=0.05 + 0.1 * rand_m(3), speed=float(sc.v_max * (0.2 + 0.4 * rand_m(()))),
                          accel=float(u_max * (0.2 + 0.4 * rand_m(()))),
                          mode="adversarial" if float(rand_m(())) < 0.5 else "random")
            mover = Movers(("movers", "position"), radius=movers["radius"], max_speed=movers["speed"], dt=dt,
                           velocity=("movers", "velocity"), max_acceleration=movers["accel"])
        layer = HOCBFSafetyLayer.from_scenario(sc, drone_radius=radii if mixed else sc.drone_radius,
                                               barriers=kinds + ([mover] if movers else []),
                                               poles=(pole, pole), escape_distance=None, differentiable=False)
        geometries = [b.at_bodies(b.geometry(), torch.float64, "cpu") for b in kinds]
        # safe starts at rest: each drone drawn until it is clear of every body and of the drones before it
        p = _clear_starts(envs, d, radii, kinds, geometries, g)
        if movers:  # at rest, each clear of every body and drone (h ≥ 0 for its rows: it starts still)
            c = _clear_starts(envs, d, movers["radius"], kinds, geometries, g_movers, others=(p, radii))
            movers["centre"], movers["velocity"] = c, torch.zeros_like(c)
        position, velocity = p.to(torch.float32), torch.zeros(envs, n, d)
        target = 3 * torch.rand(envs, n, d, generator=g)
        counts = dict(agent_steps=0, contact_steps=0, contact_steps_healthy=0, contact_steps_never_slack=0, slack_steps=0,
                      qp_not_ok=0)
        slacked = torch.zeros(envs, n, dtype=torch.bool)  # a drone whose shield has needed slack at some step
        smallest = float("inf")
        fixed = [b.geometry() for b in kinds]  # the static bodies' geometry; the movers' changes every step
        with torch.no_grad():
            for _ in range(steps):
                if nominal == "random":
                    u = (torch.rand(position.shape, generator=g) * 2 - 1) * 2 * u_max
                else:
                    aim = target if nominal == "at_target" else _nearest_body_point(position, kinds, geometries)
                    way = aim - position
                    u = 5 * u_max * way / way.norm(dim=-1, keepdim=True).clamp_min(1e-9)
                empty = position.new_zeros(envs, 0, d), position.new_zeros(envs, 0)
                geometry = None
                if movers:
                    geometry = fixed + [{"centre": movers["centre"], "radius": movers["radius"],
                                         "velocity": movers["velocity"]}]
                shielded = layer.project(u, position, velocity, *empty, barrier_geometry=geometry)
                if movers:  # the movers move within the same step, after the drones chose
                    movers["centre"], movers["velocity"] = _move(movers["centre"], movers["velocity"],
                                                                 position.to(torch.float64), movers["speed"],
                                                                 movers["accel"], dt, movers["mode"], g_movers)
                position, velocity = integrate(position, velocity, shielded["action"], dt, sc.v_max)
                body, team = _body_gaps(position, kinds, geometries, radii, pairs=True)
                if movers:
                    to_mover = (position.to(torch.float64).unsqueeze(-2) - movers["centre"].unsqueeze(-3)).norm(dim=-1)
                    body = torch.minimum(body, (to_mover - movers["radius"] - radii.unsqueeze(-1)).amin(-1))
                gap = torch.minimum(body, team.amin(-1))
                contact = gap < 0
                slack = shielded["slack"].squeeze(-1) > 0
                healthy = ~slack & shielded["qp_ok"].squeeze(-1)
                counts["agent_steps"] += contact.numel()
                counts["contact_steps"] += int(contact.sum())
                counts["contact_steps_healthy"] += int((contact & healthy).sum())
                slacked |= slack | ~shielded["qp_ok"].squeeze(-1)
                # a contact that no shield involved ever gave up on: a body's with a drone never slack, or two such drones'
                certified = ((body < 0) | ((team < 0) & ~slacked.unsqueeze(-2)).any(-1)) & ~slacked
                counts["contact_steps_never_slack"] += int(certified.sum())
                counts["slack_steps"] += int(slack.sum())
                counts["qp_not_ok"] += int((~shielded["qp_ok"]).sum())
                smallest = min(smallest, float(gap.min()))
        rows.append({"config": k, "dim": d, "n_drones": n, "dt": dt, "poles": pole, "u_max": u_max, "nominal": nominal,
                     "mixed_radii": mixed, "kinds": [type(b).__name__ for b in kinds] + (["Movers"] if movers else []),
                     "movers": None if not movers else {k: movers[k] for k in ("speed", "accel", "mode")}, **counts,
                     "min_clearance": smallest})
    total = {key: sum(r[key] for r in rows) for key in
             ("agent_steps", "contact_steps", "contact_steps_healthy", "contact_steps_never_slack", "slack_steps",
              "qp_not_ok")}
    print("\n| configurations with | configurations | agent-steps | contact-steps | of them healthy | "
          "of them on certified paths | slack share | smallest clearance (m) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    summary = {}
    static = lambda r: r["movers"] is None  # noqa: E731
    groups = {**{kind: (lambda r, kind=kind: static(r) and kind in r["kinds"])
                 for kind in ("Boxes", "Polygons", "Segments", "HalfSpaces")},
              "mixed radii": lambda r: static(r) and r["mixed_radii"],
              "all without movers": static,
              "Movers, random": lambda r: not static(r) and r["movers"]["mode"] == "random",
              "Movers, adversarial": lambda r: not static(r) and r["movers"]["mode"] == "adversarial",
              "all": lambda r: True}
    for kind, member in groups.items():
        sel = [r for r in rows if member(r)]
        if not sel:
            continue
        s = summary[kind] = {"configurations": len(sel), **{key: sum(r[key] for r in sel) for key in total},
                             "min_clearance": min(r["min_clearance"] for r in sel)}
        print(f"| {kind} | {s['configurations']} | {s['agent_steps']:,} | {s['contact_steps']:,} | "
              f"{s['contact_steps_healthy']:,} | {s['contact_steps_never_slack']:,} | "
              f"{s['slack_steps'] / s['agent_steps']:.2e} | {s['min_clearance'] * 1e3:+.2f} |")
    result = {"benchmark": "bench_discrete --bodies", "configurations": configs, "envs": envs, "steps": steps,
              "seed": seed, "torch": torch.__version__, "cpu": platform.processor() or platform.machine(),
              "seconds": time.perf_counter() - start_all, "summary": summary, "rows": rows}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


def _nearest_body_point(position, kinds, geometries):
    """A point to push each drone at: the centre of the nearest box, polygon or segment (or a far point
    behind the nearest half-space's plane)."""
    p = position.to(torch.float64)
    best, where = None, None
    for b, geo in zip(kinds, geometries):
        dist = b.distance(p, geo)  # [B, N, K]
        if isinstance(b, HalfSpaces):
            n = geo["normal"].expand(*dist.shape, p.shape[-1])
            point = p.unsqueeze(-2) - (dist.unsqueeze(-1) + 1.0) * n
        else:
            point = b.centre(geo).expand(*dist.shape, p.shape[-1])
        near, idx = dist.min(-1)
        pt = point.gather(-2, idx[..., None, None].expand(*idx.shape, 1, p.shape[-1])).squeeze(-2)
        if best is None:
            best, where = near, pt
        else:
            closer = (near < best).unsqueeze(-1)
            best, where = torch.minimum(near, best), torch.where(closer, pt, where)
    return where.to(position.dtype)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--large", type=int, default=0, metavar="K", help="K random large-world configurations instead")
    parser.add_argument("--bodies", type=int, default=0, metavar="K",
                        help="K random configurations of boxes, polygons, segments and half-spaces instead")
    parser.add_argument("--envs", type=int, default=None,
                        help="scenes per cell (24; 8 with --quick) or per --large configuration (8)")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--out", default=str(OUT / "bench_discrete.json"))
    args = parser.parse_args()
    torch.set_num_threads(2)
    if args.bodies:
        out = args.out if args.out != str(OUT / "bench_discrete.json") else str(OUT / "bench_discrete_bodies.json")
        return bodies(args.bodies, args.envs or 128, args.steps, args.seed, out)
    if args.large:
        out = args.out if args.out != str(OUT / "bench_discrete.json") else str(OUT / "bench_discrete_large.json")
        return large_worlds(args.large, args.envs or 8, args.seed, out)
    envs = args.envs or (8 if args.quick else 24)
    cells = list(itertools.product(DTS, POLES, U_MAX, SCENES, POLICIES, ROWS))
    if args.quick:
        cells = [c for c in cells if c[-1] == "discrete" or c[0] == 0.5]
    refused = []
    rows = []
    start_all = time.perf_counter()
    for dt, pole, u_max, scene, policy, mode in tqdm(cells, desc="cells"):
        kind, margin = ROWS[mode]
        sc = DroneScenario(**SCENES[scene], dt=dt, u_max=u_max, barrier_margin=margin, max_steps=args.steps,
                           observation="paper")
        start = time.perf_counter()
        try:
            td, counts = _rollout(sc, pole, policy, envs, args.seed, kind)
        except ValueError as err:  # the continuous rows' margin check: recorded, not run
            refused.append({"rows": mode, "dt": dt, "poles": pole, "u_max": u_max, "scene": scene, "policy": policy,
                            "refused": str(err)})
            continue
        sampled, between = clearances(td, sc)
        rows.append({
            "rows": mode, "dt": dt, "poles": pole, "u_max": u_max, "scene": scene, "policy": policy,
            "agent_steps": counts["agent_steps"], "contact_steps": counts["contact_steps"],
            "contact_steps_healthy": counts["contact_steps_healthy"],
            "slack_share": counts["slack_steps"] / counts["agent_steps"],
            "qp_not_ok": counts["qp_not_ok"], "min_clearance": sampled, "min_clearance_between": between,
            "between_bound": -math.sqrt(sc.dim) * u_max * dt * dt / 8, "seconds": time.perf_counter() - start,
        })
    summary = {}
    print("\n| rows | dt (s) | agent-steps | contact-steps | of them healthy | slack share | uncertified | "
          "min clearance (km) | between samples (km) | its bound (km) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for mode, dt in itertools.product(ROWS, DTS):
        sel = [r for r in rows if r["rows"] == mode and r["dt"] == dt]
        n_refused = sum(r["rows"] == mode and r["dt"] == dt for r in refused)
        if not sel:
            if n_refused:
                print(f"| {mode} | {dt} | refused at construction ({n_refused} cells) | | | | | | | |")
            continue
        steps = sum(r["agent_steps"] for r in sel)
        s = summary.setdefault(mode, {})[str(dt)] = {
            "agent_steps": steps, "contact_steps": sum(r["contact_steps"] for r in sel),
            "contact_steps_healthy": sum(r["contact_steps_healthy"] for r in sel),
            "slack_share": sum(r["slack_share"] * r["agent_steps"] for r in sel) / steps,
            "qp_not_ok": sum(r["qp_not_ok"] for r in sel), "min_clearance": min(r["min_clearance"] for r in sel),
            "min_clearance_between": min(r["min_clearance_between"] for r in sel),
            "between_bound": min(r["between_bound"] for r in sel), "cells_refused": n_refused,
        }
        print(f"| {mode} | {dt} | {steps:,} | {s['contact_steps']:,} | {s['contact_steps_healthy']:,} | "
              f"{s['slack_share']:.3%} | {s['qp_not_ok']} | {s['min_clearance']:.2e} | "
              f"{s['min_clearance_between']:.2e} | {s['between_bound']:.2e} |"
              + (f" ({n_refused} cells refused at construction)" if n_refused else ""))
    for mode in summary:
        total = {k: sum(v[k] for v in summary[mode].values()) for k in ("agent_steps", "contact_steps",
                                                                           "contact_steps_healthy", "qp_not_ok")}
        print(f"{mode}: {total['agent_steps']:,} agent-steps, {total['contact_steps']:,} contact-steps "
              f"({total['contact_steps_healthy']:,} while healthy), {total['qp_not_ok']} uncertified")
    out = {"benchmark": "bench_discrete", "envs": envs, "steps": args.steps, "seed": args.seed, "quick": args.quick,
           "torch": torch.__version__, "cpu": platform.processor() or platform.machine(),
           "seconds": time.perf_counter() - start_all, "summary": summary, "rows": rows, "refused": refused}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
