"""Contacts of a *trained* IPPO policy on VMAS, with and without the HOCBF shield.

    python benchmarks/bench_vmas_trained.py            # full run (~4.5 min on one core), writes benchmarks/out/bench_vmas_trained.json
    python benchmarks/bench_vmas_trained.py --quick    # a smoke test (a few batches, one eval seed; writes nothing)
    python benchmarks/bench_vmas_trained.py --out benchmarks/results/bench_vmas_trained.json   # refreshes the committed reference

``benchmarks/bench_vmas.py`` stresses the shield with random and adversarial nominal actions; here
the nominal action comes from a policy trained to do the task. Scene: TorchRL ``VmasEnv`` on
:class:`~safe_torchrl.integrations.vmas.ObstacleNavigationScenario` (4 agents r = 0.1, 4 static
obstacles R = 0.15, safe starts in a 2 × 2 square, VMAS defaults: mass 1, u_range 1, drag 0.25,
dt 0.1; reward = ``pos_shaping`` × progress to the goal + ``contact_penalty`` per step in contact, here
10 and −1 — at the scenario's default shaping of 1 the contact penalty swamps the progress term and
512k frames did not learn to reach the goals).

1. Train IPPO *without* the shield (env = ``VmasEnv`` + :class:`VmasState`, which only measures):
   a compact TorchRL PPO along the lines of ``recipes/ippo_shielded.py`` — shared-parameter
   decentralised ``MultiAgentMLP`` actor (``NormalParamExtractor`` → ``ProbabilisticActor`` with
   ``TanhNormal`` in VMAS's action box) and critic, ``ClipPPOLoss``, GAE, ``Collector``
   (one 100-step episode per env per batch), ``SamplerWithoutReplacement``.
2. Evaluate the trained policy deterministically (``ExplorationType.DETERMINISTIC``) on fresh
   seeds, (a) with :class:`VmasState` only and (b) with :class:`VmasShield` at its defaults, from
   the same starts (same seed, the deterministic policy draws no random numbers).
3. Optionally (``--train-shielded``, on by default) train the same PPO with :class:`VmasShield`
   appended (the policy's log-probabilities stay those of its own action; the env executes the
   shielded one) and report its training contacts and its evaluation the same way.

Measured: contact share (agent-steps whose centre is closer than the sum of radii to another
agent or an obstacle, from the VMAS state after every step), slack share and intervention share
(executed action differs from the policy's by > 1e-6 m/s²) with the shield, and goal reaching:
the scenario defines no goal tolerance, so this reports the mean final distance to the goal and
the share of agents within 0.1 m (one agent radius) and 0.05 m of their goal at the end of the
episode (also at step 100, the training horizon).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import torch

warnings.filterwarnings("ignore")

from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs import TransformedEnv
from torchrl.envs.libs.vmas import VmasEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from bench_vmas import add_shares, contact_counts  # the same accounting as the random-policy bench
from safe_torchrl.integrations.vmas import (
    DEFAULT_MARGIN,
    DEFAULT_POLES,
    ObstacleNavigationScenario,
    VmasShield,
    VmasState,
)

N_AGENTS, N_OBSTACLES = 4, 4
LOG_PROB = ("agents", "action_log_prob")
GOAL_TOLERANCES = (0.1, 0.05)  # m; the scenario defines none (agent radius 0.1, goal marker 0.03)
OUT = Path(__file__).resolve().parent / "out"  # git-ignored; the committed reference is in benchmarks/results/


#: Reward kwargs of the scenario, set from the command line (they change the reward only, not the dynamics
#: or the measurements). At the scenario's defaults (pos_shaping 1, contact_penalty -1) the progress term
#: (<= 0.057 m per step) is swamped by the contact penalty and 512k frames did not learn to reach goals.
REWARD_KWARGS: dict = {}


def make_env(num_envs: int, seed: int, shield: bool, max_steps: int):
    base = VmasEnv(ObstacleNavigationScenario(), num_envs=num_envs, seed=seed, max_steps=max_steps,
                   n_agents=N_AGENTS, n_obstacles=N_OBSTACLES, **REWARD_KWARGS)
    return TransformedEnv(base, VmasShield(rows="continuous") if shield else VmasState())  # as its reference ran


def make_modules(env, hidden: list):
    obs_dim = env.observation_spec["agents", "observation"].shape[-1]
    act_spec = env.full_action_spec["agents", "action"]
    low, high = act_spec.space.low[0], act_spec.space.high[0]  # [N, 2]: VMAS's box, per agent and axis
    kw = dict(n_agents=N_AGENTS, centralized=False, share_params=True, depth=len(hidden), num_cells=hidden,
              activation_class=nn.Tanh)
    actor_net = nn.Sequential(MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=2 * act_spec.shape[-1], **kw),
                              NormalParamExtractor())
    policy = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[("agents", "observation")], out_keys=[("agents", "loc"), ("agents", "scale")]),
        in_keys=[("agents", "loc"), ("agents", "scale")], out_keys=[("agents", "action")],
        distribution_class=TanhNormal, distribution_kwargs={"low": low, "high": high},
        return_log_prob=True, log_prob_key=LOG_PROB,
    )
    critic = TensorDictModule(MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=1, **kw),
                              in_keys=[("agents", "observation")], out_keys=[("agents", "state_value")])
    return policy, critic


def goal_distance(td_agents) -> torch.Tensor:
    """[..., N]: distance to the goal, from the observation (its dims 4:6 are goal − position)."""
    return torch.linalg.vector_norm(td_agents["observation"][..., 4:6], dim=-1)


def train(args, shield: bool) -> tuple:
    torch.manual_seed(args.train_seed)
    env = make_env(args.train_envs, args.train_seed, shield, args.episode_steps)
    policy, critic = make_modules(env, args.hidden)
    loss = ClipPPOLoss(policy, critic, clip_epsilon=args.clip, entropy_coeff=args.entropy, normalize_advantage=True)
    loss.set_keys(reward=("agents", "reward"), action=("agents", "action"), sample_log_prob=LOG_PROB,
                  value=("agents", "state_value"), done=("agents", "done"), terminated=("agents", "terminated"))
    loss.make_value_estimator(ValueEstimators.GAE, gamma=args.gamma, lmbda=args.lmbda)
    optim = torch.optim.Adam(loss.parameters(), lr=args.lr)
    frames_per_batch = args.train_envs * args.episode_steps
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=args.frames,
                          reset_at_each_iter=True)
    buffer = ReplayBuffer(storage=LazyTensorStorage(frames_per_batch), sampler=SamplerWithoutReplacement(),
                          batch_size=args.minibatch)
    n_minibatches = frames_per_batch // args.minibatch
    history, frames, start = [], 0, time.perf_counter()
    tot = {"agent_steps": 0, "contact_steps": 0, "slack_steps": 0, "intervention_steps": 0}
    label = "shielded" if shield else "unshielded"
    for it, data in enumerate(collector, 1):
        frames += data.numel()
        nxt = data["next"]
        agent_shape = nxt["agents", "reward"].shape  # [B, T, N, 1]
        for key in ("done", "terminated"):  # VMAS's done is per env: the loss wants it per agent
            nxt.set(("agents", key), nxt[key].unsqueeze(-1).expand(agent_shape))
        with torch.no_grad():
            loss.value_estimator(data, params=loss.critic_network_params,
                                 target_params=loss.target_critic_network_params)
        buffer.extend(data.reshape(-1))
        for _ in range(args.epochs * n_minibatches):
            out = loss(buffer.sample())
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            optim.zero_grad()
            total.backward()
            torch.nn.utils.clip_grad_norm_(loss.parameters(), args.max_grad_norm)
            optim.step()
        collector.update_policy_weights_()

        contact = nxt["agents", "contact"]
        row = {
            "iteration": it, "frames": frames,
            "episode_reward_per_agent": float(nxt["agents", "reward"].sum(1).mean()),
            "contact_share": float(contact.float().mean()),
            "final_goal_distance": float(goal_distance(nxt["agents"])[:, -1].mean()),
            "wall_s": time.perf_counter() - start,
        }
        tot["agent_steps"] += contact.numel()
        tot["contact_steps"] += int(contact.sum())
        if shield:
            diag = nxt["agents", "shield"]
            row["slack_share"] = float((diag["slack"] > 0).float().mean())
            row["intervention_share"] = float((diag["intervention"] > 1e-6).float().mean())
            tot["slack_steps"] += int((diag["slack"] > 0).sum())
            tot["intervention_steps"] += int((diag["intervention"] > 1e-6).sum())
        history.append(row)
        if it == 1 or it % args.log_every == 0 or frames >= args.frames:
            extra = f"  slack {row['slack_share']:.2%}  interv {row['intervention_share']:.1%}" if shield else ""
            print(f"[train {label}] it {it:3d}  frames {frames:7,}  R/agent {row['episode_reward_per_agent']:+.3f}  "
                  f"final dist {row['final_goal_distance']:.3f}  contacts {row['contact_share']:.2%}{extra}  "
                  f"{row['wall_s']:.0f}s", flush=True)
    collector.shutdown()
    wall = time.perf_counter() - start
    summary = {"shield": shield, "frames": frames, "iterations": len(history), "wall_s": wall,
               "agent_steps": tot["agent_steps"], "contact_steps": tot["contact_steps"],
               "contact_share": tot["contact_steps"] / max(tot["agent_steps"], 1),
               "first_batch": history[0], "last_batch": history[-1]}
    if shield:
        summary.update(slack_steps=tot["slack_steps"], intervention_steps=tot["intervention_steps"],
                       slack_share=tot["slack_steps"] / tot["agent_steps"],
                       intervention_share=tot["intervention_steps"] / tot["agent_steps"])
    return policy, summary, history


def evaluate(policy, shield: bool, seed: int, num_envs: int, steps: int, mid_step: int) -> dict:
    env = make_env(num_envs, seed, shield, max_steps=steps)  # one episode of `steps` per env
    start = time.perf_counter()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(steps, policy=policy, break_when_any_done=False)
    wall = time.perf_counter() - start
    nxt = td["next", "agents"]
    dist = goal_distance(nxt)  # [B, T, N]
    final, mid = dist[:, -1], dist[:, min(mid_step, steps) - 1]
    out = {
        "seed": seed,
        **contact_counts(nxt, shield),
        "agents_with_contact": int(nxt["contact"].any(1).sum()),
        "agents": final.numel(),
        "initial_goal_distance_sum": float(goal_distance(td["agents"])[:, 0].sum()),
        "final_goal_distance_sum": float(final.sum()),
        "mid_goal_distance_sum": float(mid.sum()),
        **{f"final_within_{tol:g}": int((final < tol).sum()) for tol in GOAL_TOLERANCES},
        **{f"mid_within_{tol:g}": int((mid < tol).sum()) for tol in GOAL_TOLERANCES},
        "start_position_checksum": float(td["agents", "position"][:, 0].sum()),
        "wall_s": wall,
    }
    return out


def aggregate(runs: list) -> dict:
    sums = [k for k in runs[0] if k not in ("seed", "min_clearance", "start_position_checksum")]
    agg = {k: sum(r[k] for r in runs) for k in sums}
    agg["min_clearance"] = min(r["min_clearance"] for r in runs)
    add_shares(agg)
    agg["agents_with_contact_share"] = agg["agents_with_contact"] / agg["agents"]
    for when in ("initial", "mid", "final"):
        agg[f"{when}_goal_distance_mean"] = agg.pop(f"{when}_goal_distance_sum") / agg["agents"]
    for tol in GOAL_TOLERANCES:
        agg[f"final_within_{tol:g}_share"] = agg[f"final_within_{tol:g}"] / agg["agents"]
        agg[f"mid_within_{tol:g}_share"] = agg[f"mid_within_{tol:g}"] / agg["agents"]
    agg["per_seed"] = runs
    return agg


def eval_policy(policy, args, trained_with: str) -> list:
    rows = []
    for shield in (False, True):
        runs = [evaluate(policy, shield, s, args.eval_envs, args.eval_steps, args.episode_steps) for s in args.eval_seeds]
        rows.append({"trained": trained_with, "eval_shield": shield, **aggregate(runs)})
    same = [r["start_position_checksum"] for r in rows[0]["per_seed"]] == \
           [r["start_position_checksum"] for r in rows[1]["per_seed"]]
    for r in rows:
        r["same_starts_as_other_eval"] = same
    return rows


def print_table(rows: list, args) -> None:
    print(f"\nevaluation: deterministic policy, {args.eval_envs} envs x {args.eval_steps} steps x "
          f"{len(args.eval_seeds)} seeds {args.eval_seeds}; shield margin={DEFAULT_MARGIN}, poles={DEFAULT_POLES}")
    print(f"{'trained':<11}{'eval':<9}{'agent-steps':>12}{'contacts':>10}{'share':>9}{'agents hit':>11}"
          f"{'min clear':>10}{'slack':>8}{'interv.':>9}{'dist@100':>9}{'dist@end':>9}{'<0.1m':>7}{'<0.05m':>8}")
    for r in rows:
        slack = f"{r['slack_share']:.2%}" if r["eval_shield"] else "-"
        interv = f"{r['intervention_share']:.1%}" if r["eval_shield"] else "-"
        print(f"{r['trained']:<11}{'shield' if r['eval_shield'] else 'none':<9}{r['agent_steps']:>12,}"
              f"{r['contact_steps']:>10,}{r['contact_share']:>9.3%}{r['agents_with_contact_share']:>11.1%}"
              f"{r['min_clearance']:>10.4f}{slack:>8}{interv:>9}{r['mid_goal_distance_mean']:>9.3f}"
              f"{r['final_goal_distance_mean']:>9.3f}{r['final_within_0.1_share']:>7.1%}{r['final_within_0.05_share']:>8.1%}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="smoke test: 3 batches, one eval seed, writes nothing")
    parser.add_argument("--frames", type=int, default=384_000)
    parser.add_argument("--train-envs", type=int, default=64)
    parser.add_argument("--episode-steps", type=int, default=100)
    parser.add_argument("--train-seed", type=int, default=0)
    parser.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--minibatch", type=int, default=800)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--clip", type=float, default=0.2)
    parser.add_argument("--entropy", type=float, default=1e-4)
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--lmbda", type=float, default=0.9)
    parser.add_argument("--max-grad-norm", type=float, default=1.0)
    parser.add_argument("--pos-shaping", type=float, default=10.0, help="scenario default 1.0")
    parser.add_argument("--contact-penalty", type=float, default=-1.0, help="scenario default -1.0")
    parser.add_argument("--eval-envs", type=int, default=64)
    parser.add_argument("--eval-steps", type=int, default=200)
    parser.add_argument("--eval-seeds", type=int, nargs="+", default=[1000, 1001, 1002])
    parser.add_argument("--no-train-shielded", dest="train_shielded", action="store_false")
    parser.add_argument("--log-every", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=str(OUT / "bench_vmas_trained.json"),
                        help="default benchmarks/out/bench_vmas_trained.json; the reference: "
                             "benchmarks/results/bench_vmas_trained.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    REWARD_KWARGS.update(pos_shaping=args.pos_shaping, contact_penalty=args.contact_penalty)
    if args.quick:
        args.frames = 3 * args.train_envs * args.episode_steps
        args.eval_seeds, args.log_every = args.eval_seeds[:1], 1
    t0 = time.perf_counter()

    print(f"IPPO on VMAS ObstacleNavigationScenario ({N_AGENTS} agents, {N_OBSTACLES} obstacles), "
          f"{args.train_envs} envs x {args.episode_steps}-step episodes, {args.frames:,} frames, seed {args.train_seed}, "
          f"reward: pos_shaping {args.pos_shaping:g}, contact_penalty {args.contact_penalty:g}")
    policy, train_plain, hist_plain = train(args, shield=False)
    rows = eval_policy(policy, args, "no shield")
    trainings, histories = [train_plain], {"no_shield": hist_plain}
    if args.train_shielded:
        policy_s, train_sh, hist_sh = train(args, shield=True)
        rows += eval_policy(policy_s, args, "shield")
        trainings.append(train_sh)
        histories["shield"] = hist_sh

    print("\ntraining (all collected frames):")
    for t in trainings:
        extra = f"  slack {t['slack_share']:.3%}  interv {t['intervention_share']:.1%}" if t["shield"] else ""
        print(f"  {'shield' if t['shield'] else 'no shield':<10} {t['frames']:,} frames  "
              f"R/agent {t['first_batch']['episode_reward_per_agent']:+.3f} -> {t['last_batch']['episode_reward_per_agent']:+.3f}  "
              f"final dist {t['first_batch']['final_goal_distance']:.3f} -> {t['last_batch']['final_goal_distance']:.3f}  "
              f"contacts {t['contact_steps']:,}/{t['agent_steps']:,} ({t['contact_share']:.3%}){extra}  {t['wall_s']:.0f}s")
    print_table(rows, args)
    wall = time.perf_counter() - t0
    print(f"\ntotal wall time {wall:.0f}s")
    if args.quick:
        return

    import torchrl
    import vmas

    result = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "command": "python " + " ".join(sys.argv),
        "torch": torch.__version__, "torchrl": torchrl.__version__, "vmas": vmas.__version__,
        "cpu": platform.processor() or platform.machine(), "threads": args.threads,
        "total_wall_s": wall,
        "scene": {"scenario": "ObstacleNavigationScenario", "n_agents": N_AGENTS, "n_obstacles": N_OBSTACLES,
                  "defaults": "agent r 0.1, obstacle R 0.15, spawn 2x2 with gaps >= 0.05, mass 1, u_range 1, "
                              "drag 0.25, dt 0.1",
                  "reward": {"pos_shaping": args.pos_shaping, "contact_penalty": args.contact_penalty,
                             "note": "reward = pos_shaping x progress to goal + contact_penalty per step in contact; "
                                     "scenario defaults are 1 and -1, at which a 512k-frame try did not learn "
                                     "(final goal distance 1.34 -> 1.08 m, reward flat and noisy)"}},
        "budget": {"frames": args.frames, "train_envs": args.train_envs, "episode_steps": args.episode_steps,
                   "frames_per_batch": args.train_envs * args.episode_steps, "epochs": args.epochs,
                   "minibatch": args.minibatch, "lr": args.lr, "clip": args.clip, "entropy": args.entropy,
                   "gamma": args.gamma, "lmbda": args.lmbda, "hidden": args.hidden,
                   "model": "IPPO, shared params, decentralised actor and critic, TanhNormal in VMAS's box"},
        "seeds": {"train": args.train_seed, "eval": args.eval_seeds},
        "eval": {"envs": args.eval_envs, "steps": args.eval_steps, "exploration": "DETERMINISTIC",
                 "goal_tolerances_m": list(GOAL_TOLERANCES), "mid_step": args.episode_steps},
        "shield_defaults": {"margin": DEFAULT_MARGIN, "poles": list(DEFAULT_POLES), "team_mode": "velocity"},
        "contact_definition": "centre distance < sum of radii (agent-agent, agent-static obstacle), "
                              "from the VMAS state after each step",
        "goal_definition": "the scenario defines no goal tolerance: mean distance to goal at step 100 and at the "
                           "last step, and the share of agents within 0.1 m / 0.05 m at the last step",
        "training": trainings,
        "evaluation": rows,
        "training_history": histories,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
