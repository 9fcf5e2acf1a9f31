"""`cape eval probe`: the ridge R² itself, the sites, and the command on generated PushT episodes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cape_sims.pusht import GENERATOR, STATE_NAMES

from cape import load_checkpoint
from cape.cli import main
from cape.envs.pusht.features import keypoint_features
from cape.eval.probe import SITES, ridge_r2, run_probe
from cape.state import state_feature_names, state_features


def test_ridge_r2_recovers_a_linear_map_and_not_noise() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 20))
    y = np.stack([x @ rng.normal(size=20), rng.normal(size=400)], axis=1)  # one readable, one noise
    r2, alpha = ridge_r2(x[:300], y[:300], x[300:], y[300:])
    assert r2[0] > 0.99 and r2[1] < 0.05 and alpha > 0


def test_ridge_r2_in_the_dual_when_inputs_outnumber_rows() -> None:
    rng = np.random.default_rng(1)
    latent = rng.normal(size=(120, 5))  # tokens: 500 wide, spread over a few directions, as real ones are
    x = latent @ rng.normal(size=(5, 500)) + 0.1 * rng.normal(size=(120, 500))
    y = (latent @ np.array([1.0, -2.0, 0.5, 0.0, 0.0]))[:, None]
    r2, _ = ridge_r2(x[:80], y[:80], x[80:], y[80:])
    assert r2[0] > 0.9  # 500 inputs, 80 rows: read off, not memorised


def test_state_features_turn_angles_into_sin_and_cos() -> None:
    names = ("agent_x", "block_angle")
    assert state_feature_names(names) == ("agent_x", "sin(block_angle)", "cos(block_angle)")
    f = state_features(np.array([[3.0, np.pi / 2], [4.0, -np.pi]]), names)
    assert f.shape == (2, 3) and np.allclose(f, [[3.0, 1.0, 0.0], [4.0, 0.0, -1.0]], atol=1e-6)
    with pytest.raises(ValueError, match=r"state must be \(N, 2\)"):
        state_features(np.zeros((2, 3)), names)


def test_pusht_datasets_add_the_keypoints_of_the_t() -> None:
    state = np.array([[10.0, 20.0, 256.0, 256.0, np.pi / 2]])
    names = state_feature_names(STATE_NAMES, GENERATOR)
    feats = state_features(state, STATE_NAMES, GENERATOR)
    assert len(names) == feats.shape[1] == 12 and names[-2:] == ("stem_tip_x", "stem_tip_y")
    assert np.allclose(feats[0, -2:], [256.0 - 120.0, 256.0], atol=1e-4)  # the stem turned a quarter
    assert np.allclose(feats[:, 6:], keypoint_features(state))
    assert state_feature_names(STATE_NAMES) == state_feature_names(STATE_NAMES, "another generator")  # no extras
    assert state_feature_names(("x", "y"), GENERATOR) == ("x", "y")  # another state layout: no keypoints


@pytest.mark.integration
def test_probe_command_on_generated_episodes(tiny_checkpoint: Path, tmp_path: Path, capsys) -> None:
    pytest.importorskip("gym_pusht")
    out = tmp_path / "probe.json"
    assert main(["eval", "probe", "--checkpoint", str(tiny_checkpoint), "--episodes", "4", "--seed", "3",
                 "--threads", "1", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "sin(block_angle)" in printed and "predicted" in printed
    data = json.loads(out.read_text())
    assert data["features"] == list(state_feature_names(STATE_NAMES, GENERATOR))
    assert {"sin(block_angle)", "stem_tip_x"} <= set(data["features"])
    assert set(data["r2"]) == {*SITES, "copy", "predicted*", "copy*"} - {"keypoints"}  # it has no keypoint net
    assert data["train_episodes"] == data["test_episodes"] == 2
    assert data["r2"]["copy"]["agent_x"] < 0.99  # the pusher moves in 5 steps: copying it is not perfect
    assert all(v is None or v <= 1.0 for site in data["r2"].values() for v in site.values())
    assert data["test_samples"]["state"] == 2 * 41 and data["test_samples"]["predicted"] == 2 * (41 - 5)


def test_probe_rejects_too_few_episodes_and_a_long_horizon(tiny_checkpoint: Path, capsys) -> None:
    assert main(["eval", "probe", "--checkpoint", str(tiny_checkpoint), "--episodes", "1"]) == 2
    assert "--episodes 1" in capsys.readouterr().err
    assert main(["eval", "probe", "--checkpoint", str(tiny_checkpoint), "--episodes", "2", "--horizon", "9"]) == 2
    assert "--horizon 9" in capsys.readouterr().err


def test_run_probe_needs_a_state(tiny_checkpoint: Path) -> None:
    from cape.data.format import Episode

    model = load_checkpoint(tiny_checkpoint)
    ep = Episode(np.zeros((8, 32, 32, 3), np.uint8), np.zeros((7, 2), np.float32), None)
    with pytest.raises(ValueError, match="no state"):
        run_probe(model, lambda i: ep, [0, 1], ("x",))


def test_state_cost_weighs_the_pusher_as_much_as_everything_else() -> None:
    from cape.state import cost_weights

    names = state_feature_names(STATE_NAMES, GENERATOR)
    w = cost_weights(names)
    assert w.sum() == pytest.approx(1.0) and w[:2].sum() == pytest.approx(0.5)  # agent_x, agent_y
    assert np.allclose(cost_weights(("x", "y", "z")), 1 / 3)  # no pusher features: all alike


def test_copy_baseline_and_the_moving_half() -> None:
    from cape.eval.probe import ProbeResult, _add_copy_baseline

    rng = np.random.default_rng(0)
    start = rng.normal(size=(40, 2))
    y = start.copy()
    y[20:, 1] += rng.normal(scale=3.0, size=20)  # the second ("block") feature moves in half of the rows
    res = ProbeResult(("agent_x", "block_x"))
    _add_copy_baseline(res, y.copy(), y, start, res.features)  # a perfect predictor
    assert res.r2["copy"][0] == pytest.approx(1.0) and res.r2["copy"][1] < 0.5
    assert res.r2["predicted*"] == pytest.approx([1.0, 1.0]) and res.samples["predicted*"] == 20
    assert res.r2["copy*"][1] < res.r2["predicted*"][1]
