"""TorchRL's own MAPPO/IPPO recipe on VMAS ``navigation``, with and without VmasShield.

    python benchmarks/probe_vmas_sota_ppo.py --sota PATH/TO/rl/sota-implementations/multiagent/mappo_ippo.py
    python benchmarks/probe_vmas_sota_ppo.py --sota ... --iters 1                 # one of the script's iterations
    python benchmarks/probe_vmas_sota_ppo.py --sota ... --iters 30 --frames-per-batch 6000 --eval-interval 29 \
        --variants discrete          # smaller batches, evaluated after the first and the last iteration
    python benchmarks/probe_vmas_sota_ppo.py --sota ... --ippo --mappo --no-eval  # both critics, no evaluation

The PPO companion of ``probe_vmas_sota.py`` (MADDPG): does appending the shield to someone else's
training script, and changing nothing else, keep the agents apart while they learn, and do they
still get home? This runs TorchRL's ``sota-implementations/multiagent/mappo_ippo.py`` from a
checkout of pytorch/rl (the script is run, not copied) on VMAS's own ``navigation`` scenario
(``env.scenario_name=navigation``; the scenario kwargs are the yaml's, ``n_agents: 3``), with
every ``VmasEnv`` it builds (training and evaluation) ending in ``VmasState`` (variant ``none``:
measures, changes no action) or ``VmasShield()`` at its defaults (``discrete``; ``continuous`` is
``VmasShield(rows="continuous")``).

The budget defaults to the script's own, read from the yaml beside it (500 iterations of 60,000
frames, 45 epochs in minibatches of 4,096, an evaluation of 200 episodes after every 20th
iteration); ``--iters``, ``--frames-per-batch`` (a multiple of the yaml's ``env.max_steps``),
``--epochs``, ``--minibatch``, ``--eval-interval`` and ``--eval-episodes`` shrink it. ``--mappo``
(the default, the yaml's ``model.centralised_critic: True``) and ``--ippo`` choose the critic;
both flags run both.

The script evaluates only when it has a logger, so the logger is TorchRL's ``csv`` one (the yaml
says wandb), written under the hydra folder beside ``--out``. The script renders a video frame
per evaluation step: the evaluation env renders a blank one (there is no display) and the csv
logger does not write the video (its mp4 needs torchcodec). ``--no-eval`` sets no logger, and the
script then neither logs nor evaluates.

Counted from the VMAS world after every training step and every step of the script's evaluations
(each evaluation counts each env's first episode only, as the script scores it):

* contact-steps: agent-steps whose centre is closer than the sum of radii to another agent
  (navigation has no obstacles); with the shield, agent-steps with slack and with an uncertified QP;
* at every episode end (the step whose ``done`` is set, before the reset), each agent's distance to
  its goal: *home* below the agent's radius (0.1 m; navigation ends an episode once all its agents
  are home), *on goal* below the goal's radius (0.05 m; navigation's ``on_goal``, which pays the
  final reward);
* the seconds the script spends sampling and training per iteration, and evaluating.

Prints a table and writes ``benchmarks/out/probe_vmas_sota_ppo.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from torchrl.envs import TransformedEnv
from torchrl.envs.libs.vmas import VmasEnv
from torchrl.record.loggers.csv import CSVLogger

from probe_vmas_sota import OUT, Tally, run_script
from safe_torchrl.integrations.vmas import VmasShield, VmasState

#: the budget options and where the script's yaml keeps each
BUDGET = dict(iters="collector.n_iters", frames_per_batch="collector.frames_per_batch", epochs="train.num_epochs",
              minibatch="train.minibatch_size", eval_interval="eval.evaluation_interval",
              eval_episodes="eval.evaluation_episodes")


class EpisodeTally(Tally):
    """:class:`Tally` on an unbounded world (no clamp), plus each agent's distance to its goal at every episode end.

    An episode ends on the step whose root ``done`` is set (navigation's done is the env's); the
    world is read in ``_step``, before the reset that follows. Per ending: ``episodes`` += 1,
    ``agent_episodes`` += N, ``home`` += the agents closer to their goal than their own radius (the
    tolerance of navigation's ``done``, which ends an episode once all its agents are home),
    ``on_goal`` += those closer than the goal's radius (navigation's ``on_goal``, which pays its
    final reward), ``all_home_episodes`` += 1 if all are home, ``final_distance_sum`` += the distances.
    While ``live["envs"]`` holds a [B] bool, only those envs' steps count and an env's first episode
    end clears its flag (the script's evaluation scores first episodes only).
    ``times`` gets the clock at every step. All state is in containers that ``clone()`` shares.
    Needs agents with a ``goal`` landmark, as VMAS navigation's have."""

    def __init__(self):
        super().__init__(semidim=None)  # navigation's world is unbounded by default (enforce_bounds=False)
        self.counts.update(episodes=0, agent_episodes=0, home=0, on_goal=0, all_home_episodes=0, final_distance_sum=0.0)
        self.live: dict = {}
        self.times: list = []

    def _counted(self, next_tensordict):
        return self.live.get("envs")

    def _step(self, tensordict, next_tensordict):
        self.times.append(time.perf_counter())
        super()._step(tensordict, next_tensordict)
        ended = next_tensordict.get("done").reshape(-1)
        keep = self._counted(next_tensordict)
        if keep is not None:
            ended = ended & keep
            keep &= ~ended
        if ended.any():
            agents = self.parent.base_env._env.world.agents
            distance = torch.stack([(a.state.pos - a.goal.state.pos).norm(dim=-1) for a in agents], -1)[ended]
            home = distance < torch.tensor([float(a.shape.radius) for a in agents])
            on_goal = distance < torch.tensor([float(a.goal.shape.radius) for a in agents])
            c = self.counts
            c["episodes"] += int(ended.sum())
            c["agent_episodes"] += distance.numel()
            c["home"] += int(home.sum())
            c["on_goal"] += int(on_goal.sum())
            c["all_home_episodes"] += int(home.all(-1).sum())
            c["final_distance_sum"] += float(distance.sum())
        return next_tensordict


def summary(counts: dict, shield: "str | None") -> dict:
    """The counts with their shares: per agent-step (contacts, slack), per agent-episode (home, on goal), per episode
    (all home)."""
    steps, agent_episodes = max(counts["agent_steps"], 1), max(counts["agent_episodes"], 1)
    return {**counts, "contact_share": counts["contact_steps"] / steps,
            "slack_share": counts["slack_steps"] / steps if shield else None,
            "home_share": counts["home"] / agent_episodes, "on_goal_share": counts["on_goal"] / agent_episodes,
            "all_home_share": counts["all_home_episodes"] / max(counts["episodes"], 1),
            "final_distance_mean": counts["final_distance_sum"] / agent_episodes}


def _blank_frame(*args, **kwargs) -> np.ndarray:
    return np.zeros((8, 8, 3), dtype=np.uint8)


def instrument_evaluation(env, tally: EpisodeTally, train: EpisodeTally, evaluations: list) -> None:
    """Makes ``env.rollout`` (the script's evaluation) count each env's first episode into a new entry
    of ``evaluations`` and time it, and ``env.render`` a blank frame; the rollout itself is the script's."""
    rollout, num_envs = env.rollout, env.batch_size[0]

    def counted_rollout(*args, **kwargs):
        before = dict(tally.counts)
        tally.live["envs"] = torch.ones(num_envs, dtype=torch.bool)
        start = time.perf_counter()
        try:
            return rollout(*args, **kwargs)
        finally:
            tally.live.clear()
            delta = {k: tally.counts[k] - before[k] for k in tally.counts}
            evaluations.append({"after_frames": train.counts["agent_steps"] // env.n_agents, **delta,
                                "wall_s": time.perf_counter() - start})

    env.rollout = counted_rollout
    env.render = _blank_frame


def timing(times: list, wall_s: float, start: float, iters: int, steps_per_batch: int, eval_s: float) -> dict:
    """Seconds: setup (to the first training step), sampling and training per iteration, evaluation in all.

    Sampling is the span of each batch's steps (plus one mean step); training is what is left of
    the wall time after setup, sampling and the evaluations (its losses, GAE and the collector's
    bookkeeping)."""
    t = np.asarray(times).reshape(iters, steps_per_batch)
    span = t[:, -1] - t[:, 0]
    sampling = float((span * steps_per_batch / max(steps_per_batch - 1, 1)).sum())
    setup = float(t[0, 0] - start)
    return {"setup_s": setup, "sampling_s_per_iter": sampling / iters,
            "training_s_per_iter": (wall_s - setup - sampling - eval_s) / iters, "eval_s": eval_s}


def run(script: Path, centralised: bool, shield: "str | None", budget: dict, args) -> dict:
    tallies, evaluations = [], []

    def make_env(*a, **kwargs):  # the script's VmasEnv(...) calls land here: training's first, then evaluation's
        base = VmasEnv(*a, **kwargs)
        tally = EpisodeTally()
        env = TransformedEnv(base, VmasShield(rows=shield) if shield else VmasState())
        env.append_transform(tally)
        if tallies:
            instrument_evaluation(env, tally, tallies[0], evaluations)
        tallies.append(tally)
        return env

    hydra_dir = Path(args.out).resolve().parent / "probe_vmas_sota_ppo_hydra"
    overrides = [
        f"seed={args.seed}", "env.scenario_name=navigation", f"model.centralised_critic={centralised}",
        *(f"{key}={budget[name]}" for name, key in BUDGET.items()),
        f"logger.backend={'null' if args.no_eval else 'csv'}", f"hydra.run.dir={hydra_dir}",
    ]
    # the csv logger writes the evaluation's video as mp4, which needs torchcodec; the frames are blank anyway
    log_video, CSVLogger.log_video = CSVLogger.log_video, lambda self, *a, **k: None
    start = time.perf_counter()
    try:
        wall_s = run_script(script, overrides, make_env)
    finally:
        CSVLogger.log_video = log_video
    if len(tallies) != 2:
        raise RuntimeError(f"{script.name} built {len(tallies)} VmasEnvs, expected 2 (training, evaluation)")
    train = tallies[0]
    eval_s = sum(e["wall_s"] for e in evaluations)
    return {"algorithm": "mappo" if centralised else "ippo", "shield": shield,
            "train": summary(train.counts, shield), "evaluations": [summary(e, shield) for e in evaluations],
            # the script runs frames_per_batch // max_steps envs, so a batch is max_steps steps of each
            "timing": timing(train.times, wall_s, start, budget["iters"], budget["max_steps"], eval_s),
            "wall_s": wall_s}


def script_budget(script: Path) -> dict:
    """The script's own budget (and ``max_steps``), from the yaml beside it."""
    cfg = OmegaConf.load(script.with_suffix(".yaml"))
    return {**{name: OmegaConf.select(cfg, key) for name, key in BUDGET.items()},
            "max_steps": OmegaConf.select(cfg, "env.max_steps")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sota", required=True, type=Path, help="path to pytorch/rl's mappo_ippo.py")
    parser.add_argument("--iters", type=int, help="training iterations (default: the script's)")
    parser.add_argument("--frames-per-batch", type=int,
                        help="a multiple of the yaml's env.max_steps (default: the script's)")
    parser.add_argument("--epochs", type=int, help="passes over each batch (default: the script's)")
    parser.add_argument("--minibatch", type=int, help="at most --frames-per-batch (default: the script's)")
    parser.add_argument("--eval-interval", type=int,
                        help="k: evaluate after iterations 0, k, 2k, ... (default: the script's)")
    parser.add_argument("--eval-episodes", type=int, help="episodes per evaluation (default: the script's)")
    parser.add_argument("--no-eval", action="store_true", help="no logger: the script then does not evaluate")
    parser.add_argument("--mappo", dest="algorithms", action="append_const", const="mappo",
                        help="centralised critic (the default)")
    parser.add_argument("--ippo", dest="algorithms", action="append_const", const="ippo", help="per-agent critic")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--variants", nargs="+", default=["none", "discrete"],
                        choices=["none", "discrete", "continuous"],
                        help="none: VmasState only; discrete/continuous: VmasShield(rows=...)")
    parser.add_argument("--out", default=str(OUT / "probe_vmas_sota_ppo.json"))
    args = parser.parse_args()
    if not args.sota.is_file() or not args.sota.with_suffix(".yaml").is_file():
        raise SystemExit(f"--sota {args.sota}: no such file, or no yaml beside it "
                         "(pytorch/rl's sota-implementations/multiagent/mappo_ippo.py)")
    script = args.sota.resolve()
    own = script_budget(script)
    budget = {name: own[name] if getattr(args, name) is None else getattr(args, name) for name in BUDGET}
    budget["max_steps"] = own["max_steps"]
    fpb, steps = budget["frames_per_batch"], own["max_steps"]
    counts = [budget[k] for k in ("iters", "epochs", "eval_interval", "eval_episodes")]
    if fpb < steps or fpb % steps or not 0 < budget["minibatch"] <= fpb or min(counts) < 1:
        raise SystemExit(f"budget {budget}: --frames-per-batch must be a positive multiple of env.max_steps={steps} "
                         "(the script runs frames_per_batch // max_steps envs), 0 < --minibatch <= --frames-per-batch, "
                         "and --iters, --epochs, --eval-interval, --eval-episodes >= 1")
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    shields = [None if v == "none" else v for v in args.variants]
    algorithms = list(dict.fromkeys(args.algorithms or ["mappo"]))
    rows = [run(script, a == "mappo", shield, budget, args) for a in algorithms for shield in shields]

    print("| algorithm | shield | phase | agent-steps | contact-steps | with slack | uncertified | episodes | "
          "agents home | all home | agents on goal | final distance (m) |\n"
          "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        label = f"VmasShield(rows={r['shield']!r})" if r["shield"] else "none"
        phases = [("training", r["train"])] + [(f"eval @ {e['after_frames']:,} frames", e) for e in r["evaluations"]]
        for phase, s in phases:
            print(f"| {r['algorithm'].upper()} | {label} | {phase} | {s['agent_steps']:,} | {s['contact_steps']:,} | "
                  f"{s['slack_steps'] if r['shield'] else '–'} | {s['uncertified_steps'] if r['shield'] else '–'} | "
                  f"{s['episodes']:,} | {s['home_share']:.1%} | {s['all_home_share']:.1%} | "
                  f"{s['on_goal_share']:.1%} | {s['final_distance_mean']:.3f} |")
    for r in rows:
        t = r["timing"]
        print(f"{r['algorithm'].upper()}, shield {r['shield']}: setup {t['setup_s']:.0f} s; per iteration sampling "
              f"{t['sampling_s_per_iter']:.1f} s, training {t['training_s_per_iter']:.1f} s; evaluations "
              f"{t['eval_s']:.0f} s; wall {r['wall_s']:.0f} s")
    import vmas
    scene = OmegaConf.to_container(OmegaConf.load(script.with_suffix(".yaml")).env.scenario)
    result = {"benchmark": "probe_vmas_sota_ppo", "command": " ".join(["python", *sys.argv]),
              "torch": torch.__version__, "vmas": vmas.__version__, "cpu": platform.processor() or platform.machine(),
              "threads": args.threads,
              "script": script.name, "script_sha256": hashlib.sha256(script.read_bytes()).hexdigest(),
              "scene": {"scenario": "navigation", **scene},
              "seed": args.seed, "evaluation": not args.no_eval, "budget": budget, "script_budget": own, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
