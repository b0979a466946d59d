"""TorchRL's own MADDPG/IDDPG recipe on a bounded VMAS scene with obstacles, with and without VmasShield.

    python benchmarks/probe_vmas_sota.py --sota PATH/TO/rl/sota-implementations/multiagent/maddpg_iddpg.py
    python benchmarks/probe_vmas_sota.py --sota ... --variants none discrete continuous \
        --out benchmarks/results/probe_vmas_sota.json   # the reference

The question a user asks first: does appending the shield to someone else's training script, and
changing nothing else, keep the agents apart while they learn? This runs TorchRL's
``sota-implementations/multiagent/maddpg_iddpg.py`` (from a checkout of pytorch/rl: the script is
run, not copied) with one change made from outside: every ``VmasEnv`` it builds is a VMAS env on
:class:`~safe_torchrl.integrations.vmas.ObstacleNavigationScenario` with ``world_semidim`` set (a
bounded world, where VMAS clamps positions) and, for the shielded variant,
``TransformedEnv(env, VmasShield())`` at the shield's defaults (discrete-time rows exact for VMAS's
step, the world bounds as barrier walls; ``--variants ... continuous`` adds the continuous-time rows,
``VmasShield(rows="continuous")``). The script's own config runs otherwise, with a smaller
budget (``--iters`` batches of ``--frames-per-batch`` frames, ``--epochs`` passes over each batch in
minibatches of ``--minibatch``: by default 5 × 6,000 frames, 48 updates of 1,000 per batch, so
120,000 training agent-steps) and no logger.

Counted on every training step, from the VMAS state after the step: contact-steps (agent-steps
whose centre is closer than the sum of radii to another agent or an obstacle), agent-steps at the
world's clamp (a centre within 1e-6 m of ±semidim on some axis), and with the shield the share of
agent-steps with slack and with an uncertified QP. Writes ``benchmarks/out/probe_vmas_sota.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import runpy
import sys
import time
import warnings
from pathlib import Path

import torch
from torchrl.envs import Transform, TransformedEnv
import torchrl.envs.libs.vmas as vmas_lib
from torchrl.envs.libs.vmas import VmasEnv

from safe_torchrl.integrations.vmas import ObstacleNavigationScenario, VmasShield, VmasState, contacts, world_state

OUT = Path(__file__).resolve().parent / "out"  # git-ignored; the committed reference is in benchmarks/results/

#: the scene (ObstacleNavigationScenario kwargs): 4 agents, 4 obstacles, spawned in ±1 m, world clamped at ±1.3 m;
#: pos_shaping 10 as in bench_vmas_trained (at 1 the contact penalty swamps the progress term)
SCENE = dict(n_agents=4, n_obstacles=4, world_semidim=1.3, pos_shaping=10.0)


class Tally(Transform):
    """Counts, after every step of the env it ends, contacts and clamped agents (from the VMAS world)
    and, behind a shield, its slack and uncertified QPs. Changes nothing.

    ``semidim`` None (an unbounded world) counts no clamp: ``counts`` then has no ``clamp_steps``.
    The counts live in one dict that ``clone()`` shares (TorchRL clones the transforms when a
    script wraps the env in another ``TransformedEnv``), so they are read from the original."""

    def __init__(self, semidim: "float | None"):
        super().__init__()
        self.semidim = semidim
        clamp = {} if semidim is None else dict(clamp_steps=0)
        self.counts = dict(agent_steps=0, contact_steps=0, **clamp, slack_steps=0, uncertified_steps=0)

    def _counted(self, next_tensordict) -> "torch.Tensor | None":
        """[B] bool: the envs whose step is counted; None: all of them (here; a subclass may count fewer)."""
        return None

    def _step(self, tensordict, next_tensordict):
        world = self.parent.base_env._env.world
        state = world_state(world)
        keep = self._counted(next_tensordict)
        pick = (lambda x: x) if keep is None else (lambda x: x[keep])  # every count is [B, ...]
        c = self.counts
        c["agent_steps"] += pick(state["position"]).shape[:-1].numel()
        c["contact_steps"] += int(pick(contacts(world, state)).sum())
        if self.semidim is not None:
            c["clamp_steps"] += int(pick((state["position"].abs() >= self.semidim - 1e-6).any(-1)).sum())
        shield = next_tensordict.get(("agents", "shield"), None)
        if shield is not None:
            c["slack_steps"] += int(pick(shield["slack"] > 0).sum())
            c["uncertified_steps"] += int(pick(~shield["qp_ok"]).sum())
        return next_tensordict


def run_script(script: Path, overrides: list, make_env) -> float:
    """Runs a pytorch/rl sota script (``script``, a path) as ``__main__`` with the hydra ``overrides``,
    every ``VmasEnv(...)`` it builds answered by ``make_env(...)``; returns the wall time in seconds.

    The script imports ``VmasEnv`` from torchrl at its top, so it gets ``make_env``; its folder goes
    on ``sys.path`` for its own ``utils`` package, and hydra finds its yaml beside it. ``sys.argv``,
    ``sys.path`` and torchrl's ``VmasEnv`` are restored afterwards, also when the script raises."""
    argv, path = sys.argv, list(sys.path)
    sys.argv, sys.path = [str(script), *overrides], [str(script.parent), *sys.path]
    vmas_lib.VmasEnv = make_env
    start = time.perf_counter()
    try:
        runpy.run_path(str(script), run_name="__main__")
    finally:
        sys.argv, sys.path, vmas_lib.VmasEnv = argv, path, VmasEnv
    return time.perf_counter() - start


def run(script: Path, centralised: bool, shield: "str | None", args) -> dict:
    tallies = []

    def make_env(scenario=None, **kwargs):  # the script's VmasEnv(...) calls land here
        base = VmasEnv(ObstacleNavigationScenario(), **{**kwargs, **SCENE})
        tally = Tally(SCENE["world_semidim"])
        tallies.append(tally)
        env = TransformedEnv(base, VmasShield(rows=shield) if shield else VmasState())
        env.append_transform(tally)
        return env

    overrides = [
        f"seed={args.seed}", "logger.backend=null", "eval.evaluation_episodes=1",
        f"collector.frames_per_batch={args.frames_per_batch}", f"collector.n_iters={args.iters}",
        f"train.num_epochs={args.epochs}", f"train.minibatch_size={args.minibatch}",
        f"hydra.run.dir={OUT / 'probe_vmas_sota_hydra'}",
        "env.scenario_name=obstacle_navigation", f"model.centralised_critic={centralised}",
    ]
    wall_s = run_script(script, overrides, make_env)
    counts = tallies[0].counts  # the training env (the first the script builds)
    steps = max(counts["agent_steps"], 1)
    return {"algorithm": "maddpg" if centralised else "iddpg", "shield": shield, **counts,
            "contact_share": counts["contact_steps"] / steps, "slack_share": counts["slack_steps"] / steps if shield else None,
            "wall_s": wall_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sota", required=True, type=Path, help="path to pytorch/rl's maddpg_iddpg.py")
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--frames-per-batch", type=int, default=6000)
    parser.add_argument("--epochs", type=int, default=8)
    parser.add_argument("--minibatch", type=int, default=1000,
                        help="divides --frames-per-batch (the script's sampler draws without replacement)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--variants", nargs="+", default=["none", "discrete"], choices=["none", "discrete", "continuous"],
                        help="none: VmasState only; discrete/continuous: VmasShield(rows=...)")
    parser.add_argument("--out", default=str(OUT / "probe_vmas_sota.json"))
    args = parser.parse_args()
    if not args.sota.is_file():
        raise SystemExit(f"--sota {args.sota}: no such file (pytorch/rl's sota-implementations/multiagent/maddpg_iddpg.py)")
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    shields = [None if v == "none" else v for v in args.variants]
    rows = [run(args.sota.resolve(), centralised, shield, args) for centralised in (True, False) for shield in shields]
    print("| algorithm | shield | agent-steps | contact-steps | at the clamp | with slack | uncertified | wall s |\n"
          "|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        label = f"VmasShield(rows={r['shield']!r})" if r["shield"] else "none"
        print(f"| {r['algorithm'].upper()} | {label} | {r['agent_steps']:,} | {r['contact_steps']:,} | "
              f"{r['clamp_steps']:,} | {r['slack_steps'] if r['shield'] else '–'} | "
              f"{r['uncertified_steps'] if r['shield'] else '–'} | {r['wall_s']:.0f} |")
    import vmas
    result = {"benchmark": "probe_vmas_sota", "command": " ".join(["python", *sys.argv]), "torch": torch.__version__,
              "vmas": vmas.__version__, "cpu": platform.processor() or platform.machine(), "threads": args.threads,
              "scene": {"scenario": "ObstacleNavigationScenario", **SCENE}, "seed": args.seed,
              "budget": {"iters": args.iters, "frames_per_batch": args.frames_per_batch, "epochs": args.epochs,
                         "minibatch": args.minibatch},
              "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
