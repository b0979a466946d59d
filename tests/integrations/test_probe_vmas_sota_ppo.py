"""benchmarks/probe_vmas_sota_ppo.py: TorchRL's own MAPPO/IPPO script on VMAS navigation, with and without the shield.

The episode counter is checked on VMAS alone: a goal-seeking controller brings every agent home
(navigation then ends the episode), a still one brings none. The probe itself runs TorchRL's
``sota-implementations/multiagent/mappo_ippo.py`` from a checkout of pytorch/rl, which this
repository does not carry: set ``SAFE_TORCHRL_RL_CHECKOUT`` to the checkout's root (the folder
holding ``sota-implementations/``) to run it at a tiny budget; without it that test is skipped.
"""

from __future__ import annotations

import importlib
import json
import os
from pathlib import Path

import pytest

pytest.importorskip("vmas", reason="vmas is an optional extra (pip install 'safe_torchrl[vmas]')")

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.libs.vmas import VmasEnv

from safe_torchrl.integrations.vmas import VmasState

ROOT = Path(__file__).resolve().parents[2]
CHECKOUT = os.environ.get("SAFE_TORCHRL_RL_CHECKOUT")
SCRIPT = Path(CHECKOUT or ".") / "sota-implementations" / "multiagent" / "mappo_ippo.py"

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def probe():
    """benchmarks/probe_vmas_sota_ppo.py as a module: it imports its sibling probe_vmas_sota by name, as a
    script run from benchmarks/ does, so benchmarks/ is on sys.path while this module's tests run, and only then."""
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(ROOT / "benchmarks"))
        yield importlib.import_module("probe_vmas_sota_ppo")


def navigation(probe, max_steps: int, num_envs: int = 4):
    tally = probe.EpisodeTally()
    env = TransformedEnv(VmasEnv("navigation", num_envs=num_envs, max_steps=max_steps, seed=0, n_agents=3), VmasState())
    env.append_transform(tally)
    return env, tally


def goal_seeking(env, gain: float = 0.0):
    """Full PD force toward each agent's goal (gain 0: no force at all)."""
    agents = env.base_env._env.world.agents

    def act(td):
        error = torch.stack([a.goal.state.pos - a.state.pos for a in agents], -2)
        velocity = torch.stack([a.state.vel for a in agents], -2)
        td["agents", "action"] = (gain * (2.0 * error - 1.5 * velocity)).clamp(-1.0, 1.0)
        return td

    return act


def test_episode_ends_count_agents_home(probe):
    env, tally = navigation(probe, max_steps=400)
    env.rollout(400, policy=goal_seeking(env, gain=1.0), break_when_any_done=False)
    s = probe.summary(tally.counts, shield=None)
    # every env's first episode ended by termination (all agents within their radius of their goal)
    assert s["episodes"] >= 4 and s["agent_episodes"] == 3 * s["episodes"]
    assert s["home_share"] == 1.0 and s["all_home_share"] == 1.0 and s["final_distance_mean"] < 0.1


def test_still_agents_are_not_home_and_truncated_episodes_count(probe):
    env, tally = navigation(probe, max_steps=20)
    env.rollout(40, policy=goal_seeking(env, gain=0.0), break_when_any_done=False)
    s = probe.summary(tally.counts, shield=None)
    assert s["agent_steps"] == 40 * 4 * 3 and s["episodes"] == 2 * 4  # truncated at 20 and 40 steps, every env
    # navigation spawns agents and goals at least 0.25 m apart
    assert s["home"] == s["on_goal"] == s["all_home_episodes"] == 0 and s["final_distance_mean"] > 0.2


@pytest.mark.skipif(not SCRIPT.is_file(), reason="set SAFE_TORCHRL_RL_CHECKOUT to a pytorch/rl checkout (the folder "
                                                 "holding sota-implementations/multiagent/mappo_ippo.py)")
def test_probe_runs_torchrls_mappo_ippo_with_and_without_the_shield(run_script, tmp_path):
    out = tmp_path / "probe.json"
    iters, fpb, episodes = 2, 1000, 5
    run_script("benchmarks/probe_vmas_sota_ppo.py", "--sota", SCRIPT, "--iters", iters, "--frames-per-batch", fpb,
               "--epochs", 1, "--minibatch", 500, "--eval-interval", 1, "--eval-episodes", episodes, "--ippo",
               "--out", out)
    result = json.loads(out.read_text())
    assert {"command", "torch", "vmas", "script_sha256", "scene", "budget", "script_budget", "rows"} <= result.keys()
    assert result["scene"]["scenario"] == "navigation"
    assert result["budget"] == {**result["budget"], "iters": iters, "frames_per_batch": fpb, "epochs": 1,
                                "minibatch": 500, "eval_interval": 1, "eval_episodes": episodes}
    assert set(result["script_budget"]) >= {"iters", "frames_per_batch", "epochs", "minibatch", "max_steps"}
    rows = {r["shield"]: r for r in result["rows"]}
    assert [r["algorithm"] for r in result["rows"]] == ["ippo", "ippo"] and set(rows) == {None, "discrete"}
    n = result["scene"]["n_agents"]
    for shield, r in rows.items():
        train = r["train"]
        assert train["agent_steps"] == iters * fpb * n  # every training step is counted
        assert train["episodes"] >= iters * fpb // result["budget"]["max_steps"]  # at least every env's truncation
        for s in [train, *r["evaluations"]]:
            assert all(0.0 <= s[k] <= 1.0 for k in ("contact_share", "home_share", "on_goal_share", "all_home_share"))
        # the script evaluates after iterations 0 and 1; each evaluation scores each env's first episode
        assert [e["after_frames"] for e in r["evaluations"]] == [fpb, 2 * fpb]
        assert [e["episodes"] for e in r["evaluations"]] == [episodes, episodes]
        assert {"setup_s", "sampling_s_per_iter", "training_s_per_iter", "eval_s"} == r["timing"].keys()
    shielded, bare = rows["discrete"], rows[None]
    assert bare["train"]["contact_steps"] > 0  # the count can fail: the same script's agents touch without the shield
    for s in [shielded["train"], *shielded["evaluations"]]:
        assert s["contact_steps"] == 0 and s["uncertified_steps"] == 0 and s["slack_share"] is not None
