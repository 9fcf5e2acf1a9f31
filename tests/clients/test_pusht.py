"""The PushT runner (clients/pusht/run.py) plays `cape eval mpc`'s protocol with only cape_client and gym-pusht.

Levels: the exported episodes are cape eval mpc's and gym-pusht's public API lands on them and steps them exactly
as `PushTSim` does (states and pixels); the runner's defaults and success test equal cape eval mpc's (its
schedule, seeds and success rate are cape eval mpc's own functions, from cape_client.mpc); the HTTP policy's
actions equal the in-process planner's step by step (same checkpoint, same seeds, PNG is lossless); and the two
command lines give the same per-episode outcomes, the runner with cape and torch unimportable (and, slow, in a
fresh venv holding only cape-client and gym-pusht). A tiny random model mostly fails, so the action-level check is
the one with teeth.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cape_client import CapeClient
from cape_client import runner as loop
from cape_sims.pusht import PushTSim, PushTState, reached

from cape.checkpoint import load_model
from cape.envs.pusht import SPEC, PushT
from cape.eval.episodes import GoalEpisode, export, make_episodes
from cape.eval.mpc import run_episode
from cape.eval.policies import LocalPolicy, MPCOptions, spec_bounds
from cape.plan.cem import CEMConfig
from clients.pusht import run as runner
from tests.clients.conftest import server_settings
from tests.support.live import LiveServer

ROOT = Path(__file__).resolve().parents[2]
SMALL = {"horizon": 4, "samples": 16, "elites": 4, "iterations": 2}  # the tiny model's max horizon is 4
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
# Runs a script with `cape` and `torch` unimportable: the runner must need neither.
NO_CAPE = textwrap.dedent("""
    import importlib.abc, runpy, sys
    class Refuse(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("cape", "torch"):
                raise ImportError(f"the runner imported {name}")
    sys.meta_path.insert(0, Refuse())
    sys.argv = sys.argv[1:]
    runpy.run_path(sys.argv[0], run_name="__main__")
""")


@pytest.fixture(scope="module")
def fp32_server(tiny_checkpoint: Path) -> Iterator[LiveServer]:
    """A server planning in fp32 as `cape eval mpc` does (an `auto` dtype may pick bf16 on this CPU)."""
    live = LiveServer(server_settings(tiny_checkpoint, dtype="fp32")).start()
    yield live
    live.stop()


def runner_episodes(data: dict[str, Any]) -> runner.EpisodesFile:
    return runner.EpisodesFile.model_validate(data)


@pytest.fixture(scope="module")
def exported() -> tuple[dict[str, Any], list[GoalEpisode]]:
    """`cape eval episodes --seed 3 --episodes 4` and `cape eval mpc`'s own episodes of the same seed."""
    return export(3, 4), make_episodes(PushT(96), 3, 4)


def test_exported_episodes_are_cape_eval_mpcs(exported: tuple[dict[str, Any], list[GoalEpisode]]) -> None:
    data, episodes = exported
    assert data["protocol"]["goal_steps"] == 5 and data["protocol"]["hold_steps"] == SPEC.hold_steps
    for rec, ep in zip(data["episodes"], episodes, strict=True):
        assert rec["start"] == ep.start.vector.tolist() and rec["goal"] == ep.goal.vector.tolist()
        assert rec["block_moving"] == ep.block_moving
    assert any(r["start_reset"][2:4] != r["start"][2:4] for r in data["episodes"])  # the reset order matters


def test_gym_pusht_lands_on_the_episodes_and_renders_their_goal_frames(
        exported: tuple[dict[str, Any], list[GoalEpisode]]) -> None:
    data, episodes = exported
    env, sim = runner.make_env(96), PushTSim(96, SPEC.hold_steps)
    world = runner.PushTWorld(runner.PUSHT, runner_episodes(data).protocol.success)
    for ep, goal in zip(runner_episodes(data).episodes, episodes, strict=True):
        np.testing.assert_array_equal(world.goal_frame(ep), goal.goal_frame)
        _, info = env.reset(options={"reset_to_state": ep.start_reset})
        np.testing.assert_allclose(pose(info), sim.set_state(goal.start).vector, rtol=0, atol=1e-9)


def pose(info: dict[str, Any]) -> np.ndarray:
    return np.concatenate([info["pos_agent"], info["block_pose"]])


def test_hold_steps_gym_pusht_as_cape_sim_does_pixel_for_pixel(
        exported: tuple[dict[str, Any], list[GoalEpisode]]) -> None:
    """The runner's relative -> absolute mapping and 5-step hold = PushTSim.step, to the last bit and pixel,
    including moves that the table's edge clips."""
    data, episodes = exported
    env, sim, rng = runner.make_env(96), PushTSim(96, SPEC.hold_steps), np.random.default_rng(0)
    for ep, goal in zip(runner_episodes(data).episodes, episodes, strict=True):
        obs, _ = env.reset(options={"reset_to_state": ep.start_reset})
        sim.set_state(goal.start)
        for move in [*goal.recorded, *rng.uniform(-80, 80, (6, 2)).astype(np.float32), np.float32([-600, 700])]:
            obs, info = runner.hold(env, obs, move, runner.PUSHT.hold_steps)
            np.testing.assert_array_equal(pose(info), sim.step(move).vector)
            np.testing.assert_array_equal(obs["pixels"], sim.render())


def test_shipped_episodes_file_is_cape_eval_mpc_seed_1() -> None:
    shipped = json.loads(runner.EPISODES_FILE.read_text())
    fresh = export(1, 8)
    assert shipped["episodes"][:8] == fresh["episodes"]
    assert shipped["protocol"] == {**fresh["protocol"], "episodes": len(shipped["episodes"])}
    assert 20 <= len(shipped["episodes"]) <= 100 and shipped["format"] == PushT.episodes_format
    loaded = loop.load_episodes(runner.EpisodesFile, runner.EPISODES_FILE, 3)
    assert loaded.protocol.seed == 1 and [e.index for e in loaded.episodes] == [0, 1, 2]


def test_defaults_and_pusht_facts_equal_cape_eval_mpcs() -> None:
    from cape_client import InfoResponse

    from cape.config import CapeConfig
    from cape.envs.pusht.scripted import MAX_MOVE
    from cape.plan.inverse import model_default_planner
    from service.settings import Settings

    s = Settings()  # a server's defaults, as its /v1/info reports them (service/routers/info.py) for a model
    space = s.space_for(CapeConfig.preset("demo"))  # without a dynamics head
    info = InfoResponse(encoder="x", image_size=96, action_dim=2, action_names=["x", "y"], horizon=5,
                        checkpoint_sha256="0" * 64, default_space=space, default_cost=CEMConfig.cost,
                        default_planner=model_default_planner(CapeConfig.preset("demo")),
                        defaults={"horizon": s.default_horizon, "samples": s.default_samples,
                                  "iterations": s.default_iterations, "elites": s.default_elites})
    opts = loop.options(loop.parse_args([], "", runner.EPISODES_FILE), info)
    assert {f.name: getattr(opts, f.name) for f in dataclasses.fields(opts)} == {
        f.name: getattr(MPCOptions(), f.name) for f in dataclasses.fields(opts)}
    assert runner.PUSHT.hold_steps == SPEC.hold_steps and runner.PUSHT.high == (MAX_MOVE, MAX_MOVE) == tuple(
        -x for x in runner.PUSHT.low)


def as_runner(opts: MPCOptions) -> loop.Options:
    return loop.Options(**{f.name: getattr(opts, f.name) for f in dataclasses.fields(loop.Options)})


def test_success_test_equals_cape_eval_mpcs() -> None:
    rng = np.random.default_rng(0)
    success = runner.Success(position_px=20.0, angle_rad=np.pi / 9)
    verdicts = []
    for _ in range(2000):
        goal = np.array([*rng.uniform(50, 450, 4), rng.uniform(-np.pi, np.pi)])
        state = goal + np.array([*rng.normal(0, 9, 4), rng.normal(0, 0.3) + 2 * np.pi * rng.integers(-1, 2)])
        info = {"pos_agent": state[:2], "block_pose": state[2:]}
        ours = runner.reached(info, goal.tolist(), success)
        assert ours == reached(PushTState(state), PushTState(goal)), (state, goal)
        verdicts.append(ours)
    assert 0.2 < np.mean(verdicts) < 0.8  # both sides of the thresholds were tried


def test_an_absolute_action_contract_is_refused() -> None:
    from cape_client import InfoResponse

    info = InfoResponse(encoder="x", image_size=64, action_dim=2, action_names=["x", "y"], horizon=5,
                        checkpoint_sha256="0" * 64, action_contract={"names": ["x", "y"], "relative": False})
    with pytest.raises(SystemExit, match="absolute"):
        loop.contract_of(info, runner.PUSHT)
    info = info.model_copy(update={"action_contract": info.action_contract.model_copy(
        update={"relative": True, "hold_steps": 3, "low": [-5.0, -6.0], "high": [5.0, 6.0], "frame_size": [64, 64]})})
    assert loop.contract_of(info, runner.PUSHT) == loop.Contract(3, (-5.0, -6.0), (5.0, 6.0), 64, "px")
    with pytest.raises(SystemExit, match="no full action contract"):  # the arm's runner has no fallback
        loop.contract_of(info.model_copy(update={"action_contract": None}))


class Recorder:
    """Keeps every chunk of actions a policy of the episode loop hands out (`cape_client.episode.Policy`)."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.actions = policy, []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.policy, name)

    def reset(self, ep: Any, goal: np.ndarray) -> None:
        self.policy.reset(ep, goal)

    def act(self, frame: np.ndarray, t: int, prefix: np.ndarray | None = None) -> np.ndarray:
        out = np.asarray(self.policy.act(frame, t, prefix), dtype=np.float32)
        self.actions.append(out)
        return out

    def cost(self) -> tuple[int, float]:
        return self.policy.cost()


@pytest.mark.integration
def test_http_runner_plans_and_plays_what_cape_eval_mpc_does(
        fp32_server: LiveServer, tiny_checkpoint: Path, exported: tuple[dict[str, Any], list[GoalEpisode]]) -> None:
    data, episodes = runner_episodes(exported[0]), exported[1]
    opts, sim = MPCOptions(**SMALL), PushT(image_size=96)
    local = Recorder(LocalPolicy(load_model(tiny_checkpoint, threads=1), opts, seed=3,  # as the server's worker
                             bounds=spec_bounds(SPEC)))
    world = runner.PushTWorld(runner.PUSHT, data.protocol.success)
    with CapeClient(fp32_server.url) as client:
        remote = Recorder(loop.RemotePolicy(client, as_runner(opts), runner.PUSHT, data.protocol, pad="zero"))
        for ep, goal in zip(data.episodes, episodes, strict=True):
            a = run_episode(sim, goal, local, max_steps=8)
            b = loop.run_episode(world, ep, remote, max_steps=8)
            assert (a.success, a.steps, a.plans) == (b.success, b.steps, len(b.latencies))
    assert len(local.actions) == len(remote.actions) > 2
    for x, y in zip(local.actions, remote.actions, strict=True):
        np.testing.assert_allclose(y, x, atol=1e-4)


@pytest.mark.parametrize("overlap", [False, True])
def test_http_runner_plays_a_plan_latency_as_cape_eval_mpc_does(
        fp32_server: LiveServer, tiny_checkpoint: Path, exported: tuple[dict[str, Any], list[GoalEpisode]],
        overlap: bool) -> None:
    """--latency-steps 1 [--overlap]: the runner's holds and prefixes are cape eval mpc's, action for action."""
    from cape_client.mpc import PlanLatency

    data, episodes = runner_episodes(exported[0]), exported[1]
    opts, sim, latency = MPCOptions(**{**SMALL, "horizon": 3}), PushT(image_size=96), PlanLatency(1, overlap)
    local = Recorder(LocalPolicy(load_model(tiny_checkpoint, threads=1), opts, seed=3, bounds=spec_bounds(SPEC)))
    world = runner.PushTWorld(runner.PUSHT, data.protocol.success)
    with CapeClient(fp32_server.url) as client:
        limit = client.info().space_horizons[opts.space]
        remote = Recorder(loop.RemotePolicy(client, as_runner(opts), runner.PUSHT, data.protocol, "zero", limit))
        for ep, goal in zip(data.episodes, episodes, strict=True):
            a = run_episode(sim, goal, local, 8, latency=latency)
            b = loop.run_episode(world, ep, remote, max_steps=8, delay=loop.Delay(latency, 2))
            assert (a.success, a.steps, a.plans) == (b.success, b.steps, len(b.latencies))
    assert len(local.actions) == len(remote.actions) > 2
    for x, y in zip(local.actions, remote.actions, strict=True):
        np.testing.assert_allclose(y, x, atol=1e-4)


def compare_with_cape_eval_mpc(python: Path, script: Path, url: str, checkpoint: Path, tmp_path: Path) -> None:
    """The runner (`python script`, cape and torch refused) vs `cape eval mpc`: seed 1, 3 episodes."""
    small = [f"--{k}={v}" for k, v in SMALL.items()]
    http_json, local_json, gif = tmp_path / "http.json", tmp_path / "local.json", tmp_path / "episode.gif"
    ran = subprocess.run([str(python), "-c", NO_CAPE, str(script), "--url", url, "--episodes", "3", *small,
                          "--json", str(http_json), "--gif", str(gif)],
                         capture_output=True, text=True, env=ENV, timeout=300, check=False, cwd=tmp_path)
    assert ran.returncode == 0, ran.stderr[-3000:]
    assert "success" in ran.stdout and "latency per step" in ran.stdout and "held 5 steps" in ran.stdout
    cape = subprocess.run([sys.executable, "-m", "cape.cli", "eval", "mpc", "--checkpoint", str(checkpoint),
                           "--episodes", "3", "--seed", "1", *small, "--threads", "1", "--json", str(local_json)],
                          capture_output=True, text=True, env=ENV, timeout=300, check=False, cwd=tmp_path)
    assert cape.returncode == 0, cape.stderr[-3000:]
    http = json.loads(http_json.read_text())["per_episode"]
    local = [e["cape"] for e in json.loads(local_json.read_text())["per_episode"]]
    assert len(http) == len(local) == 3
    assert sum(h["success"] != c["success"] for h, c in zip(http, local, strict=True)) <= 1
    assert all((h["steps"], h["plans"]) == (c["steps"], c["plans"])
               for h, c in zip(http, local, strict=True) if h["success"] == c["success"])
    assert all(len(h["latency_ms"]) == h["plans"] for h in http)
    assert gif.stat().st_size > 0


@pytest.mark.integration
def test_runner_cli_without_cape_or_torch_matches_cape_eval_mpc(fp32_server: LiveServer, tiny_checkpoint: Path,
                                                                 tmp_path: Path) -> None:
    compare_with_cape_eval_mpc(Path(sys.executable), ROOT / "clients/pusht/run.py", fp32_server.url, tiny_checkpoint,
                               tmp_path)


@pytest.mark.slow
@pytest.mark.integration
def test_runner_in_a_fresh_venv_with_only_cape_client_and_gym_pusht(fp32_server: LiveServer, tiny_checkpoint: Path,
                                                                      tmp_path: Path) -> None:
    """What a user copies: the runner and its episodes file, outside the repository, in a venv holding
    cape-client and gym-pusht from the package index (as tests/clients/test_install.py installs)."""
    src, user = tmp_path / "cape-client", tmp_path / "user"
    shutil.copytree(ROOT / "clients/python", src, ignore=shutil.ignore_patterns("*.egg-info", "build", "__pycache__"))
    user.mkdir()
    for name in ("run.py", runner.EPISODES_FILE.name):
        shutil.copy(ROOT / "clients/pusht" / name, user / name)
    py = tmp_path / "venv" / "bin" / "python"
    subprocess.run([sys.executable, "-m", "venv", str(tmp_path / "venv")], check=True, timeout=120)
    pip = subprocess.run([str(py), "-m", "pip", "install", "-q", str(src), "gym-pusht"], capture_output=True,
                         text=True, timeout=900, check=False)
    assert pip.returncode == 0, pip.stderr[-3000:]
    for module in ("torch", "cape"):
        found = subprocess.run([str(py), "-c", f"import {module}"], capture_output=True, text=True, check=False,
                               cwd=user)
        assert found.returncode != 0 and f"No module named '{module}'" in found.stderr
    compare_with_cape_eval_mpc(py, user / "run.py", fp32_server.url, tiny_checkpoint, user)


def test_a_model_that_proposes_is_replanned_after_every_step() -> None:
    """A server whose model plans with its inverse head by default: the runner sends that planner and, unless
    told otherwise, executes one action per plan (PLANNER_EXECUTE, cape eval mpc's m for it)."""
    from cape_client import InfoResponse

    info = InfoResponse(encoder="x", image_size=96, action_dim=2, action_names=["x", "y"], horizon=5,
                        checkpoint_sha256="0" * 64, default_space="latent", default_cost="final",
                        default_planner="inverse", defaults={"horizon": 5, "samples": 300, "iterations": 15,
                                                             "elites": 10})
    opts = loop.options(loop.parse_args([], "", runner.EPISODES_FILE), info)
    assert (opts.planner, opts.execute) == ("inverse", 1)
    opts = loop.options(loop.parse_args(["--execute", "3", "--planner", "cem"], "", runner.EPISODES_FILE), info)
    assert (opts.planner, opts.execute) == ("cem", 3)
