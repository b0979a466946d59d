"""Where the main job's time goes: one DDPG update of the default run, taken apart.

    python benchmarks/profile_update.py                 # writes benchmarks/out/profile_update.json
    python benchmarks/profile_update.py --threads 1

The recipe's own components on its default config (``recipes/maddpg_cbf.yaml`` as the recipe
composes it): the actor ending in the safety layer, the centralised critic, DDPGLoss with target
networks, the route imitation term, Adam and SoftUpdate, on a batch of 1024 transitions from a
rollout of the deterministic actor. The whole update is timed twice, interleaved: as the recipe runs
it (``RouteImitationDDPGLoss``, the imitation read from the actor loss's own pass) and with the
imitation as a second pass of the network (``RouteImitationLoss.regularise``). Reports the median time of the whole update and of its parts
(each timed alone, so they need not add up: the backward pass runs through all of them) and the
top operators by self CPU time from ``torch.profiler``. Collection's share of an iteration is
``bench_train.py``'s.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from torch.profiler import profile
from torchrl.objectives import SoftUpdate

from safe_torchrl.models import make_critic
from safe_torchrl.training import build_actor, build_imitation, make_ddpg_loss, make_env, make_scenario, register_schema

ROOT = Path(__file__).resolve().parents[1]


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "profile_update.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    register_schema()
    with initialize_config_dir(config_dir=str(ROOT / "recipes"), version_base="1.3"):
        cfg = compose("maddpg_cbf")
    sc = make_scenario(cfg)
    actor, _ = build_actor(cfg, sc)
    critic = make_critic(sc, centralized=True, hidden=cfg.model.hidden, share_params=cfg.model.share_params)
    imitation = build_imitation(cfg, sc, actor)
    loss = make_ddpg_loss(actor, critic, cfg.optim.gamma, imitation, float(cfg.optim.imitation))
    separate = make_ddpg_loss(actor, critic, cfg.optim.gamma)  # the same weights, its own targets
    opt = torch.optim.Adam(loss.parameters(), lr=1e-4)
    soft = SoftUpdate(loss, tau=cfg.optim.tau)
    soft_separate = SoftUpdate(separate, tau=cfg.optim.tau)
    env = make_env(cfg, sc, cfg.env.num_envs, 0)
    with torch.no_grad():
        data = env.rollout(sc.max_steps, actor, break_when_any_done=False).reshape(-1)
    generator = torch.Generator().manual_seed(1)

    def batch():
        return data[torch.randint(0, data.shape[0], (cfg.buffer.batch_size,), generator=generator)]

    def update():  # the recipe's
        out = loss(batch())
        opt.zero_grad()
        (out["loss_value"] + out["loss_actor"] + out["loss_imitation"]).backward()
        opt.step()
        soft.step()

    def update_separate():  # the imitation as its own pass of the network
        b = batch()
        out = separate(b)
        actor_loss, _ = imitation.regularise(out["loss_actor"], b, float(cfg.optim.imitation))
        opt.zero_grad()
        (out["loss_value"] + actor_loss).backward()
        opt.step()
        soft_separate.step()

    b = batch()
    whole, whole_separate = [], []
    for _ in range(args.repeats):  # interleaved, so that the machine's noise falls on both alike
        whole.append(median_ms(update, 1))
        whole_separate.append(median_ms(update_separate, 1))
    rows = {"the whole update": statistics.median(whole),
            "the whole update, imitation as a second pass": statistics.median(whole_separate)}
    with torch.no_grad():
        rows["actor forward (network, chain, layer)"] = median_ms(lambda: actor(b.clone()), args.repeats)
        rows["actor network and chain, no layer"] = median_ms(lambda: actor[:-1](b.clone()), args.repeats)
        rows["critic forward"] = median_ms(lambda: critic(actor(b.clone())), args.repeats) \
            - rows["actor forward (network, chain, layer)"]
        rows["loss forward (DDPGLoss)"] = median_ms(lambda: loss(b), args.repeats)
        rows["imitation term forward"] = median_ms(lambda: imitation(b), args.repeats)
    with profile() as prof:
        for _ in range(5):
            update()
    ops = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:12]
    total = sum(e.self_cpu_time_total for e in prof.key_averages())
    top = [{"op": e.key, "self_cpu_share": e.self_cpu_time_total / total, "calls_per_update": e.count / 5}
           for e in ops]

    print(f"one update of the default run (batch {cfg.buffer.batch_size}, {args.threads} threads), median of "
          f"{args.repeats}")
    print("| part | ms |\n|---|---:|")
    for name, ms in rows.items():
        print(f"| {name} | {ms:.1f} |")
    print("\n| operator | self CPU share | calls per update |\n|---|---:|---:|")
    for t in top:
        print(f"| {t['op']} | {100 * t['self_cpu_share']:.1f} % | {t['calls_per_update']:.0f} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"threads": args.threads, "batch": cfg.buffer.batch_size,
                               "updates_per_iteration": cfg.optim.updates_per_batch, "parts_ms": rows,
                               "top_operators": top, "machine": platform.processor() or platform.machine(),
                               "torch": torch.__version__}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
