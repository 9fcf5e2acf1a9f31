"""The arm's runner (clients/metaworld/run.py) plays `cape eval mpc --env metaworld-*`'s protocol with only
cape_client and Meta-World.

Levels, as for PushT (tests/clients/test_pusht.py): the exported episodes are cape eval mpc's and land exactly
(full MuJoCo states through JSON); the runner's success test equals the environment's; the HTTP policy's actions
equal the in-process planner's step by step on a 4-D model served beside a 2-D one; and the runner's command
line, with cape and torch unimportable, gives cape eval mpc's per-episode outcomes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cape_client import CapeClient
from cape_client import runner as loop
from cape_sims.metaworld import MetaWorldState, StateRecord

pytest.importorskip("metaworld")

from cape.checkpoint import load_model
from cape.envs.metaworld import SPECS, MetaWorldPush, MetaWorldReach
from cape.eval.episodes import GoalEpisode, export, make_episodes
from cape.eval.mpc import run_episode
from cape.eval.policies import LocalPolicy, MPCOptions, spec_bounds
from clients.metaworld import run as runner
from tests.clients.test_pusht import ENV, NO_CAPE, SMALL, Recorder, as_runner
from tests.support.live import IsolatedSettings, LiveServer, tiny_arm_checkpoint_at

pytestmark = pytest.mark.integration  # the real simulator (MuJoCo, EGL) everywhere
ROOT = Path(__file__).resolve().parents[2]
GOAL_STEPS = 4


@pytest.fixture(scope="module")
def exported() -> tuple[dict[str, Any], list[GoalEpisode]]:
    """`cape eval episodes --env metaworld-reach --seed 3 --episodes 3` and cape eval mpc's own episodes (reach:
    the hand always has somewhere to go, so every episode plans)."""
    return (export(3, 3, GOAL_STEPS, 96, "metaworld-reach"),
            make_episodes(MetaWorldReach(96), 3, 3, goal_steps=GOAL_STEPS))


def test_exported_episodes_are_cape_eval_mpcs_and_land_exactly(
        exported: tuple[dict[str, Any], list[GoalEpisode]]) -> None:
    data, episodes = exported
    parsed = runner.EpisodesFile.model_validate_json(json.dumps(data))  # through JSON text, as the runner reads it
    assert parsed.protocol.task == "reach-v3" and parsed.protocol.hold_steps == SPECS["reach-v3"].hold_steps
    assert parsed.protocol.success == runner.Success(part="hand", radius_m=0.05)
    world = runner.ArmWorld(loop.Contract(5, (-1.0,) * 4, (1.0,) * 4, 96), parsed.protocol)
    for rec, ep in zip(parsed.episodes, episodes, strict=True):
        assert rec.goal.vector == ep.goal.vector.tolist() and rec.block_moving == ep.block_moving
        np.testing.assert_array_equal(world.goal_frame(rec), ep.goal_frame)
        frame, done = world.start(rec)
        assert not done
        for action in ep.recorded:  # the recorded actions from the exact start land on the goal state
            frame, done = world.step(action)
        np.testing.assert_array_equal(world.sim.vector(), ep.goal.vector)
        np.testing.assert_array_equal(frame, ep.goal_frame)


def test_push_exports_its_object_success_rule() -> None:
    data = runner.EpisodesFile.model_validate(export(3, 1, 3, 96, "metaworld-push"))
    assert data.protocol.success == runner.Success(part="object", radius_m=0.05) and data.protocol.task == "push-v3"


def test_a_bare_vector_cannot_be_recorded_and_a_wrong_sized_state_is_refused() -> None:
    with pytest.raises(ValueError, match="full simulator state"):
        StateRecord.of(MetaWorldState(np.zeros(7)))
    sim = MetaWorldPush(16)
    state = sim.reset(np.random.default_rng(0))
    short = StateRecord.of(state).model_copy(update={"physics": [0.0, 1.0]})
    with pytest.raises(ValueError, match="physics values"):
        sim.set_state(short.state())


def test_success_test_equals_the_environments() -> None:
    rng, verdicts = np.random.default_rng(0), []
    for env, part in ((MetaWorldReach(16), "hand"), (MetaWorldPush(16), "object")):
        success = runner.Success(part=part, radius_m=0.05)
        for _ in range(500):
            goal = MetaWorldState(rng.uniform(-0.3, 0.3, 7))
            state = MetaWorldState(goal.vector + rng.normal(0, 0.03, 7))
            ours = runner.reached(state, goal, success)
            assert ours == env.reached(state, goal)
            verdicts.append(ours)
    assert 0.2 < np.mean(verdicts) < 0.8


def test_a_two_dimensional_model_is_refused(exported: tuple[dict[str, Any], list[GoalEpisode]]) -> None:
    protocol = runner.EpisodesFile.model_validate(exported[0]).protocol
    with pytest.raises(SystemExit, match="pick the arm model"):
        runner.ArmWorld(loop.Contract(5, (-80.0, -80.0), (80.0, 80.0), 96), protocol)


@pytest.fixture(scope="module")
def arm_server(tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[LiveServer, Path]]:
    """The PushT model first (the default), the arm second: the runner must ask for "arm"."""
    arm = tiny_arm_checkpoint_at(tmp_path_factory.mktemp("arm") / "arm.safetensors")
    settings = IsolatedSettings(checkpoints={"pusht": tiny_checkpoint, "arm": arm}, threads=1, max_wait_ms=5,
                                default_samples=32, default_iterations=3, default_elites=8, access_log=False,
                                dtype="fp32", request_timeout_s=60)
    live = LiveServer(settings).start()
    yield live, arm
    live.stop()


def test_http_runner_plans_and_plays_what_cape_eval_mpc_does(
        arm_server: tuple[LiveServer, Path], exported: tuple[dict[str, Any], list[GoalEpisode]]) -> None:
    (live, arm), data = arm_server, runner.EpisodesFile.model_validate(exported[0])
    opts, env = MPCOptions(**SMALL), MetaWorldReach(96)
    local = Recorder(LocalPolicy(load_model(arm, threads=1), opts, seed=3, bounds=spec_bounds(SPECS["reach-v3"])))
    with CapeClient(live.url, model=runner.MODEL) as client:
        contract = loop.contract_of(client.info())
        world = runner.ArmWorld(contract, data.protocol)
        remote = Recorder(loop.RemotePolicy(client, as_runner(opts), contract, data.protocol, pad="zero"))
        for ep, goal in zip(data.episodes, exported[1], strict=True):
            a = run_episode(env, goal, local, max_steps=6)
            b = loop.run_episode(world, ep, remote, max_steps=6)
            assert (a.success, a.steps, a.plans) == (b.success, b.steps, len(b.latencies))
    assert len(local.actions) == len(remote.actions) > 2
    for x, y in zip(local.actions, remote.actions, strict=True):
        np.testing.assert_allclose(y, x, atol=1e-4)


def test_runner_cli_without_cape_or_torch_matches_cape_eval_mpc(
        arm_server: tuple[LiveServer, Path], exported: tuple[dict[str, Any], list[GoalEpisode]],
        tmp_path: Path) -> None:
    (live, arm), episodes = arm_server, tmp_path / "episodes.json"
    episodes.write_text(json.dumps(exported[0]))
    small = [f"--{k}={v}" for k, v in SMALL.items()]
    http_json, local_json, gif = tmp_path / "http.json", tmp_path / "local.json", tmp_path / "episode.gif"
    ran = subprocess.run([sys.executable, "-c", NO_CAPE, str(ROOT / "clients/metaworld/run.py"), "--url", live.url,
                          "--episodes-file", str(episodes), "--episodes", "0", *small, "--json", str(http_json),
                          "--gif", str(gif)], capture_output=True, text=True, env=ENV, timeout=300, check=False,
                         cwd=tmp_path)
    assert ran.returncode == 0, ran.stderr[-3000:]
    assert "model arm" in ran.stdout and "held 5 steps" in ran.stdout and "Traceback" not in ran.stderr
    cape = subprocess.run([sys.executable, "-m", "cape.cli", "eval", "mpc", "--env", "metaworld-reach", "--checkpoint",
                           str(arm), "--episodes", "3", "--seed", "3", "--goal-steps", str(GOAL_STEPS), *small,
                           "--threads", "1", "--json", str(local_json)],
                          capture_output=True, text=True, env=ENV, timeout=300, check=False, cwd=tmp_path)
    assert cape.returncode == 0, cape.stderr[-3000:]
    http = json.loads(http_json.read_text())["per_episode"]
    local = [e["cape"] for e in json.loads(local_json.read_text())["per_episode"]]
    assert [(h["success"], h["steps"], h["plans"]) for h in http] == [
        (c["success"], c["steps"], c["plans"]) for c in local]
    assert gif.stat().st_size > 0


@pytest.mark.parametrize(("name", "env", "goal_steps"),
                         [("reach", "metaworld-reach", 10), ("push", "metaworld-push", 20)])
def test_shipped_episodes_files_are_cape_eval_mpc_seed_1(name: str, env: str, goal_steps: int) -> None:
    path = ROOT / f"clients/metaworld/episodes_{name}_seed1.json"
    shipped, fresh = json.loads(path.read_text()), export(1, 2, goal_steps, 96, env)
    assert shipped["episodes"][:2] == fresh["episodes"]
    assert shipped["protocol"] == {**fresh["protocol"], "episodes": len(shipped["episodes"])}
    assert loop.load_episodes(runner.EpisodesFile, path, 3).protocol.goal_steps == goal_steps


def test_a_missing_or_malformed_episodes_file_ends_the_runner_saying_where(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match=r"nope.json: No such file"):
        loop.load_episodes(runner.EpisodesFile, tmp_path / "nope.json", None)
    data = json.loads((ROOT / "clients/metaworld/episodes_reach_seed1.json").read_text())
    del data["episodes"][1]["goal"]["physics"]
    (bad := tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(SystemExit, match=r"not a EpisodesFile: 1 problems, first at episodes\.1\.goal\.physics"):
        loop.load_episodes(runner.EpisodesFile, bad, None)


def test_a_rate_over_no_episodes_is_written_as_null(tmp_path: Path) -> None:
    loop.write_json(tmp_path / "r.json", {"block_moving_success_rate": float("nan"), "rows": [1.0, float("inf")]})
    assert json.loads((tmp_path / "r.json").read_text()) == {"block_moving_success_rate": None, "rows": [1.0, None]}


@pytest.mark.parametrize("name", ["reach", "push"])
def test_the_runner_plays_the_files_planning_defaults_as_cape_eval_mpc_does(name: str) -> None:
    from cape_client import InfoResponse

    from cape.cli import build_parser
    from cape.cli.eval_mpc import env_defaults
    from cape.envs import get_env

    info = InfoResponse(encoder="x", image_size=96, action_dim=4, action_names=["a"] * 4, horizon=5,
                        checkpoint_sha256="0" * 64, default_space="dynamics", default_cost="final",
                        defaults={"horizon": 5, "samples": 300, "iterations": 15, "elites": 10})
    path = ROOT / f"clients/metaworld/episodes_{name}_seed1.json"
    planning = loop.load_episodes(runner.EpisodesFile, path, 1).protocol.planning
    opts = loop.options(loop.parse_args([], "", path), info, planning)
    args = build_parser().parse_args(["eval", "mpc", "--env", f"metaworld-{name}"])
    env_defaults(args, get_env(f"metaworld-{name}").spec)
    assert (opts.horizon, opts.execute, opts.shrink) == (args.horizon, args.execute, args.shrink)
    assert opts.space == (args.space or "dynamics")  # unset in both: the model's (the server's) default
    flagged = loop.options(loop.parse_args(["--execute", "1", "--shrink", "--space", "projected"], "", path), info,
                           planning)
    assert (flagged.execute, flagged.shrink, flagged.space) == (1, True, "projected")
