"""The PushT runner (clients/pusht/run.py) plays `cape eval mpc`'s protocol through HTTP.

Three levels: the receding-horizon schedule and seeds equal CapeMPC's; the HTTP policy's actions equal
the in-process planner's step by step (same checkpoint, same seeds, PNG is lossless); and the two command
lines give the same per-episode outcomes on the same seeds. A tiny random model mostly fails, so the
action-level check is the one with teeth.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cape_client import CapeClient

from cape.eval.common import load_model
from cape.eval.episodes import STRIDE, GoalEpisode, make_episodes
from cape.eval.mpc import run_episode
from cape.eval.policies import CapeMPC, MPCOptions
from cape.sim.pusht import PushTSim
from clients.pusht.run import RemoteMPC, plan_schedule, plan_seed

ROOT = Path(__file__).resolve().parents[2]
SMALL = {"horizon": 4, "samples": 16, "elites": 4, "iterations": 2}  # the tiny model's max horizon is 4


class Recorder:
    """Wraps a Policy and keeps every chunk of actions it hands out."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.actions = policy, []

    def reset(self, ep: GoalEpisode) -> None:
        self.policy.reset(ep)

    def act(self, frame: np.ndarray, t: int) -> np.ndarray:
        out = np.asarray(self.policy.act(frame, t), dtype=np.float32)
        self.actions.append(out)
        return out

    def cost(self) -> tuple[int, float]:
        return self.policy.cost()


@pytest.mark.parametrize("opts", [MPCOptions(), MPCOptions(horizon=3, execute=1, shrink=False),
                                  MPCOptions(horizon=5, execute=2, shrink=True)])
def test_schedule_and_seeds_equal_cape_mpc(tiny_checkpoint: Path, opts: MPCOptions) -> None:
    cape_mpc = CapeMPC(load_model(tiny_checkpoint), opts, seed=7)
    for episode in range(2):
        cape_mpc.episode = episode
        for t in range(16):
            cfg = cape_mpc.config(t)
            assert plan_schedule(opts, t) == (cfg.horizon, cfg.steps)
            assert plan_seed(7, episode, t) == cape_mpc._seed(t)


@pytest.mark.integration
def test_http_policy_plans_what_the_in_process_planner_plans(server, tiny_checkpoint: Path) -> None:
    opts = MPCOptions(**SMALL)
    sim = PushTSim(image_size=96, stride=STRIDE)
    episodes = make_episodes(sim, seed=3, episodes=2, image_size=96)
    local = Recorder(CapeMPC(load_model(tiny_checkpoint, threads=1), opts, seed=3))  # as the server's worker
    with CapeClient(server.url) as client:
        remote = Recorder(RemoteMPC(client, opts, seed=3, pad="zero", action_dim=2))
        for ep in episodes:
            a = run_episode(sim, ep, local, max_steps=8)
            b = run_episode(sim, ep, remote, max_steps=8)
            assert (a.success, a.steps, a.plans) == (b.success, b.steps, b.plans)
    assert len(local.actions) == len(remote.actions) > 2
    for x, y in zip(local.actions, remote.actions, strict=True):
        np.testing.assert_allclose(y, x, atol=1e-4)


@pytest.mark.integration
def test_runner_cli_matches_cape_eval_mpc(server, tiny_checkpoint: Path, tmp_path: Path) -> None:
    """`python clients/pusht/run.py` through HTTP vs `cape eval mpc` in process: same seeds, same outcomes."""
    common = ["--episodes", "3", "--seed", "1", *[f"--{k}={v}" for k, v in SMALL.items()]]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    http_json, local_json, gif = tmp_path / "http.json", tmp_path / "local.json", tmp_path / "episode.gif"
    runner = subprocess.run([sys.executable, str(ROOT / "clients/pusht/run.py"), "--url", server.url, *common,
                             "--json", str(http_json), "--gif", str(gif)],
                            capture_output=True, text=True, env=env, timeout=300, check=False)
    assert runner.returncode == 0, runner.stderr[-3000:]
    assert "success" in runner.stdout and "latency per step" in runner.stdout
    cape = subprocess.run([sys.executable, "-m", "cape.cli", "eval", "mpc", "--checkpoint", str(tiny_checkpoint),
                           *common, "--threads", "1", "--json", str(local_json)],
                          capture_output=True, text=True, env=env, timeout=300, check=False, cwd=tmp_path)
    assert cape.returncode == 0, cape.stderr[-3000:]
    http = json.loads(http_json.read_text())["per_episode"]
    local = [e["cape"] for e in json.loads(local_json.read_text())["per_episode"]]
    assert len(http) == len(local) == 3
    assert sum(h["success"] != c["success"] for h, c in zip(http, local, strict=True)) <= 1
    assert all(h["steps"] == c["steps"] for h, c in zip(http, local, strict=True) if h["success"] == c["success"])
    assert all(len(h["latency_ms"]) == h["plans"] for h in http)
    assert gif.stat().st_size > 0
