"""`cape plan IMAGE GOAL`: a plan from two real PNG files, through the CLI entry point."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cape_client.wire import PlanResponse
from PIL import Image

from cape import CapeConfig, CapeModel, save_checkpoint
from cape.cli import main

FAST = ["--samples", "20", "--elites", "4", "--iterations", "2"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("plan")
    rng = np.random.default_rng(0)
    for name in ("frame", "goal"):
        Image.fromarray(rng.integers(0, 256, (24, 24, 3), dtype=np.uint8)).save(root / f"{name}.png")
    save_checkpoint(CapeModel(CapeConfig.preset("tiny")), root / "tiny.safetensors")
    return root


def run(files, *extra, json_name=None):
    args = ["plan", str(files / "frame.png"), str(files / "goal.png"), "--checkpoint", str(files / "tiny.safetensors")]
    if json_name:
        args += ["--json", str(files / json_name)]
    return main([*args, *FAST, *extra])


def test_plan_prints_the_plan_and_writes_the_server_fields(files, capsys):
    assert run(files, "--steps", "2", "--seed", "3", json_name="p.json") == 0
    out = capsys.readouterr().out
    assert "H = 4, N = 20, K = 4, J = 2" in out and "seed 3" in out
    assert out.count("<- execute") == 2
    result = json.loads((files / "p.json").read_text())
    assert np.array(result["plan"]).shape == (4, 2) and result["actions"] == result["plan"][:2]
    assert len(result["costs"]) == 2 and result["seed"] == 3 and result["horizon"] == 4
    assert 0.0 <= result["cost"] <= 2.0 and {"encode", "plan"} <= set(result["timing_ms"])  # 1 - cos
    # The server's answer model, less batch_size (nothing is batched here), in its field order.
    assert list(result) == [f for f in PlanResponse.model_fields if f != "batch_size"]
    assert PlanResponse.model_validate(result).seed == 3


def test_a_seed_makes_the_plan_reproducible(files):
    plans = []
    for seed, name in [("5", "a.json"), ("5", "b.json"), ("6", "c.json")]:
        assert run(files, "--seed", seed, json_name=name) == 0
        plans.append(json.loads((files / name).read_text())["plan"])
    assert plans[0] == plans[1] and plans[0] != plans[2]


def test_bounds_hold_in_raw_units(files):
    assert run(files, "--seed", "0", "--low", "-0.1", "-0.3", "--high", "0.1", "0.05", json_name="b.json") == 0
    plan = np.array(json.loads((files / "b.json").read_text())["plan"], dtype=np.float32)  # the planner's dtype
    assert (plan >= np.float32([-0.1, -0.3])).all() and (plan <= np.float32([0.1, 0.05])).all()


def test_a_prefix_plans_after_it_as_the_server_does(files):
    """`--prefix`: the plan starts after the prefix and equals the library's (same seed, same knobs)."""
    import torch

    from cape import load_checkpoint
    from cape.images import read_frame
    from cape.plan.cem import CEMConfig, plan_images

    assert run(files, "--seed", "4", "--horizon", "2", "--prefix", "[[0.5, -0.5]]", "--dtype", "fp32",
               json_name="x.json") == 0
    result = json.loads((files / "x.json").read_text())
    model = load_checkpoint(files / "tiny.safetensors")
    frames = [read_frame(files / f"{n}.png")[None] for n in ("frame", "goal")]
    prefix = model.normalize_actions(torch.tensor([[0.5, -0.5]]))[None]
    _, info = plan_images(model, *frames, CEMConfig(horizon=2, samples=20, elites=4, iterations=2), seeds=[4],
                          prefix=prefix)
    assert np.array(result["plan"]).shape == (2, 2)
    assert np.allclose(result["plan"], info.plan[0].tolist())


def test_the_bundled_pusht_checkpoint_is_the_default(tmp_path, capsys):
    frame = np.full((96, 96, 3), 255, dtype=np.uint8)
    frame[40:56, 40:56] = (120, 120, 200)
    Image.fromarray(frame).save(tmp_path / "frame.png")
    Image.fromarray(np.roll(frame, 8, axis=1)).save(tmp_path / "goal.png")
    assert main(["plan", str(tmp_path / "frame.png"), str(tmp_path / "goal.png"), *FAST, "--seed", "0"]) == 0
    out = capsys.readouterr().out
    assert "(pusht_pixels.safetensors): H = 5" in out and "dx" in out and "dy" in out


@pytest.mark.parametrize(("extra", "needle"), [
    (["--low", "-1", "-1"], "--low and --high go together"),
    (["--low", "-1", "-1", "-1", "--high", "1", "1", "1"], "bounds have 3 dims"),
    (["--low", "1", "1", "--high", "0", "2"], "low[0]=1.0 > high[0]=0.0"),
    (["--steps", "7"], "steps=7"),
    (["--horizon", "9"], "horizon=9 exceeds the model's max horizon 4"),
    (["--elites", "30"], "elites=30"),
    (["--horizon", "0"], "horizon=0"),
    (["--seed", "-1"], "--seed -1: must be in [0, 2**63)"),
    (["--device", "bogus"], "--device 'bogus': not a torch device"),
    (["--prefix", "[[1, 2, 3]]"], "--prefix rows have 3 numbers, the model's actions 2"),
    (["--prefix", "[[1, 2]]"], "only 0 fit before the plan"),  # H defaults to the model's whole horizon
])
def test_bad_options_exit_2_with_a_message(files, capsys, extra, needle):
    assert run(files, *extra) == 2
    assert needle in capsys.readouterr().err


@pytest.mark.parametrize(("value", "needle"), [("[1, 2]", "must be P x A rows"), ("oops", "not JSON rows")])
def test_a_malformed_prefix_exits_2_at_parse_time(files, capsys, value, needle):
    with pytest.raises(SystemExit) as exit_info:
        run(files, "--prefix", value)
    assert exit_info.value.code == 2 and needle in capsys.readouterr().err


@pytest.mark.parametrize("value", ["0", "-2", "many"])
def test_bad_threads_exit_2_with_the_choices(files, capsys, value):
    with pytest.raises(SystemExit) as exit_info:
        run(files, "--threads", value)
    assert exit_info.value.code == 2
    assert f"--threads={value!r}: use 'auto' or a thread count >= 1" in capsys.readouterr().err


def test_elites_default_to_at_most_the_samples(files, capsys):
    assert main(["plan", str(files / "frame.png"), str(files / "goal.png"), "--checkpoint",
                 str(files / "tiny.safetensors"), "--samples", "5", "--iterations", "2", "--seed", "0"]) == 0
    assert "N = 5, K = 5" in capsys.readouterr().out


def test_a_bad_json_path_fails_before_planning(files, capsys):
    for target, needle in [(files, "is a folder"), (files / "frame.png" / "p.json", "frame.png is a file")]:
        assert run(files, "--seed", "0", "--json", str(target)) == 2
        captured = capsys.readouterr()
        assert needle in captured.err and "<- execute" not in captured.out


def test_bad_files_exit_2_naming_the_file(files, tmp_path, capsys):
    (tmp_path / "notes.png").write_text("not pixels")
    goal, ckpt = str(files / "goal.png"), str(files / "tiny.safetensors")
    assert main(["plan", str(tmp_path / "notes.png"), goal, "--checkpoint", ckpt]) == 2
    assert "notes.png: not an image" in capsys.readouterr().err
    assert main(["plan", str(tmp_path / "missing.png"), goal, "--checkpoint", ckpt]) == 2
    assert "missing.png does not exist" in capsys.readouterr().err
    assert main(["plan", goal, goal, "--checkpoint", str(tmp_path / "none.safetensors")]) == 2
    assert "none.safetensors" in capsys.readouterr().err


@pytest.mark.integration
def test_the_readme_command_runs_verbatim(tmp_path):
    """README.md's `cape plan` line, as a user types it from the repository root (the shipped frames)."""
    root = Path(__file__).resolve().parents[3]
    section = re.search(r"<!-- cli-plan:start -->\n```bash\n(.*?)```", (root / "README.md").read_text(), re.S)
    assert section, "README.md lost its cli-plan block"
    command = section.group(1).strip()
    assert command.startswith("cape plan clients/examples/frame.png clients/examples/goal.png")
    cape = shutil.which("cape", path=str(Path(sys.executable).parent)) or shutil.which("cape")
    assert cape, "the cape entry point is not installed"
    out, kept = root / "plan.json", tmp_path / "kept.json"
    if out.exists():  # a developer's own plan.json from trying the README: put back afterwards
        shutil.move(out, kept)
    try:
        done = subprocess.run([cape, *command.split()[1:]], cwd=root, capture_output=True, text=True,
                              timeout=300, check=False)
        assert done.returncode == 0, done.stderr
        assert done.stdout.count("<- execute") == 1
        assert len(json.loads(out.read_text())["actions"]) == 1
    finally:
        out.unlink(missing_ok=True)
        if kept.exists():
            shutil.move(kept, out)



def test_the_inverse_planner_proposes_from_the_files(files, capsys):
    """A model with an inverse head plans with it by default (no search: the seed changes nothing); without the
    head, --planner inverse exits 2 with the fix."""
    save_checkpoint(CapeModel(CapeConfig.preset("tiny").replace(inverse_hidden=16)), files / "inv.safetensors")
    plans = []
    for seed in ("1", "2"):
        assert main(["plan", str(files / "frame.png"), str(files / "goal.png"), "--checkpoint",
                     str(files / "inv.safetensors"), "--steps", "1", "--seed", seed, "--json",
                     str(files / "inv.json")]) == 0
        plans.append(json.loads((files / "inv.json").read_text()))
    assert plans[0]["plan"] == plans[1]["plan"] and len(plans[0]["actions"]) == 1
    assert np.array(plans[0]["plan"]).shape == (4, 2)
    assert run(files, "--planner", "inverse") == 2
    assert "cape fit-inverse" in capsys.readouterr().err
