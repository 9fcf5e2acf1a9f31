"""Every `cape eval` command that generates held-out episodes takes `--env`: the arm's episodes through probe,
actions and retrieval, with the arm's state names and action range; and the extras a command needs follow."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cape.cli import build_parser, main, needed_extras
from cape.eval.actions import pair_bounds
from cape.eval.sources import generate_episodes
from tests.support.live import tiny_arm_checkpoint_at

pytest.importorskip("metaworld")
pytestmark = pytest.mark.integration  # MuJoCo renders the episodes
ARM = ["--env", "metaworld-reach", "--episodes", "2", "--seed", "3", "--image-size", "16", "--threads", "1"]


@pytest.fixture(scope="module")
def arm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_arm_checkpoint_at(tmp_path_factory.mktemp("arm") / "arm.safetensors")


def test_probe_reads_the_arms_state(arm: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "probe", "--checkpoint", str(arm), *ARM, "--json", str(tmp_path / "p.json")]) == 0
    assert "hand_x" in capsys.readouterr().out and "object_z" in (tmp_path / "p.json").read_text()


def test_actions_plan_within_the_arms_range(arm: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "actions", "--checkpoint", str(arm), *ARM, "--pairs", "3", "--horizon", "2", "--samples",
                 "8", "--elites", "2", "--iterations", "1", "--steps", "4"]) == 0
    assert "3 pairs" in capsys.readouterr().out
    source = generate_episodes(3, 1, 2, 16, "metaworld-reach")
    bounds = pair_bounds(source, source.spec.action_units)
    assert bounds is not None and bounds.low.tolist() == [-1.0] * 4 and bounds.high.tolist() == [1.0] * 4


def test_retrieval_names_the_environment(arm: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    assert main(["eval", "retrieval", "--checkpoint", str(arm), *ARM, "--steps", "6", "--pool-episodes", "2",
                 "--horizons", "1", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["data"] == "generated metaworld-reach"


def test_extras_follow_the_environment_unless_a_file_is_read() -> None:
    parse = build_parser().parse_args
    assert needed_extras(parse(["eval", "retrieval", "--env", "metaworld-push"])) == ("arm",)
    assert needed_extras(parse(["eval", "retrieval"])) == ("sim",)
    assert needed_extras(parse(["eval", "probe", "--data", "x.safetensors"])) == ()
    assert needed_extras(parse(["eval", "mpc", "--env", "metaworld-reach"])) == ("arm",)


@pytest.mark.parametrize(("env", "expected"), [
    ("pusht", {"goal_steps": 5, "horizon": 5, "execute": 5, "shrink": True, "space": None}),
    ("metaworld-reach", {"goal_steps": 10, "horizon": 5, "execute": 5, "shrink": True, "space": "latent"}),
    ("metaworld-push", {"goal_steps": 20, "horizon": 10, "execute": 2, "shrink": False, "space": None}),
])
def test_mpc_flags_left_out_take_the_environments_planning_defaults(env: str, expected: dict) -> None:
    from cape.cli.eval_mpc import env_defaults
    from cape.envs import get_env

    args = build_parser().parse_args(["eval", "mpc", "--env", env])
    env_defaults(args, get_env(env).spec)
    assert {k: getattr(args, k) for k in expected} == expected
    given = build_parser().parse_args(["eval", "mpc", "--env", env, "--goal-steps", "7", "--horizon", "3",
                                       "--execute", "1", "--shrink", "--space", "projected"])
    env_defaults(given, get_env(env).spec)  # a flag given wins
    assert (given.goal_steps, given.horizon, given.execute, given.shrink, given.space) == (7, 3, 1, True,
                                                                                           "projected")


def test_a_checkpoint_of_another_action_space_is_refused_naming_the_model_to_use(
        arm: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "mpc", "--checkpoint", str(arm), "--env", "pusht", "--episodes", "1", "--threads", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "4-dim actions" in err[0] and "PushT takes 2" in err[0] and "`pusht` model" in err[0]
    assert main(["eval", "probe", "--checkpoint", str(arm), "--env", "pusht", "--episodes", "2"]) == 2
    assert "leave --checkpoint out" in capsys.readouterr().err


def test_a_model_names_the_environment_it_was_trained_on() -> None:
    from cape import ARM_CHECKPOINT, PUSHT_CHECKPOINT
    from cape.checkpoint import load_model
    from cape.envs import env_of_model

    # the bundled models predate the contract's `env`: their data's generator names it
    assert (env_of_model(load_model(PUSHT_CHECKPOINT)), env_of_model(load_model(ARM_CHECKPOINT))) == (
        "pusht", "metaworld-push")
