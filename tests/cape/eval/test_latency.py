"""`cape eval mpc --latency-steps D`: the simulator runs on while a plan takes D model steps, blocking or not."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gym_pusht")

from cape_client.mpc import PlanLatency

from cape import load_checkpoint
from cape.cli import main
from cape.eval.episodes import make_episodes
from cape.eval.mpc import run_episode
from cape.eval.policies import LocalPolicy, MPCOptions

pytestmark = pytest.mark.integration
OPTS = MPCOptions(horizon=5, execute=3, samples=12, elites=3, iterations=2, space="latent")
FIXED = MPCOptions(horizon=5, execute=3, samples=12, elites=3, iterations=2, space="latent", shrink=False)


class Spy(LocalPolicy):
    """LocalPolicy that records when it is asked, with which prefix, and what it answered."""

    def reset(self, ep, goal):
        super().reset(ep, goal)
        self.calls: list[tuple[int, int, np.ndarray]] = []

    def act(self, frame, t, prefix=None):
        actions = super().act(frame, t, prefix)
        self.calls.append((t, 0 if prefix is None else len(prefix), actions))
        return actions


@pytest.fixture(scope="module")
def model(tiny_checkpoint: Path):
    return load_checkpoint(tiny_checkpoint)


def test_no_latency_is_the_usual_protocol_blocking_or_not(sim, model) -> None:
    ep = make_episodes(sim, 0, 2)[1]
    usual = run_episode(sim, ep, LocalPolicy(model, OPTS, seed=0), max_steps=9)
    for overlap in (False, True):
        r = run_episode(sim, ep, LocalPolicy(model, OPTS, seed=0), 9, latency=PlanLatency(0, overlap))
        assert (r.success, r.steps, r.plans, r.errors) == (usual.success, usual.steps, usual.plans, usual.errors)


def test_blocking_holds_still_for_each_plan(sim, model) -> None:
    ep = make_episodes(sim, 0, 1)[0]
    spy = Spy(model, FIXED, seed=0)
    r = run_episode(sim, ep, spy, 10, latency=PlanLatency(2, overlap=False))
    assert [t for t, _, _ in spy.calls] == [0, 5, 10][:r.plans]  # 2 held + 3 executed per plan
    assert all(p == 0 for _, p, _ in spy.calls) and r.steps == 10


def test_overlap_plans_during_the_chunk_with_its_rest_as_the_prefix(sim, model, monkeypatch) -> None:
    ep = make_episodes(sim, 0, 1)[0]
    spy = Spy(model, FIXED, seed=0)  # a fixed horizon: each plan holds 3 actions (H = 3 after a prefix of 2)
    executed: list[np.ndarray] = []
    step = sim.step
    monkeypatch.setattr(sim, "step", lambda a: executed.append(np.asarray(a)) or step(a))
    steps = run_episode(sim, ep, spy, 11, latency=PlanLatency(2, overlap=True)).steps
    (t0, p0, first), (t1, p1, second), *_ = spy.calls
    assert (t0, p0) == (0, 0) and (t1, p1) == (3, 2)  # 2 held; at step 3 the chunk's last 2 actions remain
    assert np.allclose(executed[2:5], first) and np.allclose(executed[5:8], second)  # no hold between chunks
    assert steps == 11 and len(spy.calls) >= 3


def test_the_cli_reports_both_paired(tiny_checkpoint: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "lat.json"
    argv = ["eval", "mpc", "--env", "pusht", "--checkpoint", str(tiny_checkpoint), "--episodes", "2",
            "--samples", "12", "--iterations", "2", "--elites", "3", "--max-steps", "6", "--execute", "3",
            "--space", "latent", "--latency-steps", "1", "--json", str(out), "--threads", "1"]
    assert main(argv) == 0
    assert "overlap vs blocking: McNemar p" in capsys.readouterr().out
    data = json.loads(out.read_text())["latency"]
    assert data["steps"] == 1 and {"cape_blocking_d1", "cape_overlap_d1"} <= set(data)
    assert len(data["cape_overlap_d1"]["per_episode"]) == 2 and 0 <= data["mcnemar_p_overlap_vs_blocking"] <= 1
