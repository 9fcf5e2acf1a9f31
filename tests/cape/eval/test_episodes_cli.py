"""`cape eval episodes`: cape eval mpc's held-out episodes as JSON, with gym-pusht reset vectors that land."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cape_sims.pusht import PushTState

from cape.cli import main
from cape.envs.pusht import PushT, reset_to_state
from cape.eval.episodes import make_episodes


def test_writes_the_episodes_cape_eval_mpc_plays(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "eps.json"
    assert main(["eval", "episodes", "--seed", "2", "--episodes", "3", "--goal-steps", "4", "--out", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    data = json.loads(out.read_text())
    episodes = make_episodes(PushT(96), 2, 3, goal_steps=4)
    assert data["protocol"]["seed"] == 2 and data["protocol"]["goal_steps"] == 4 and data["protocol"]["max_steps"] == 12
    assert [e["goal"] for e in data["episodes"]] == [e.goal.vector.tolist() for e in episodes]
    assert [e["seed"] for e in data["episodes"]] == [{"entropy": 2, "spawn_key": [i]} for i in range(3)]


def test_no_episodes_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "episodes", "--episodes", "0", "--out", str(tmp_path / "e.json")]) == 2
    assert "--episodes 0" in capsys.readouterr().err
    assert not (tmp_path / "e.json").exists()


def test_a_reset_vector_that_misses_its_state_is_caught() -> None:
    sim = PushT(96)
    state = PushTState(np.array([100.0, 200.0, 250.0, 260.0, 1.2]))
    sim.check_reset(reset_to_state(state), state.vector.tolist())  # lands
    with pytest.raises(RuntimeError, match=r"lands .* away"):
        sim.check_reset(state.vector.tolist(), state.vector.tolist())  # the naive vector turns the block away
