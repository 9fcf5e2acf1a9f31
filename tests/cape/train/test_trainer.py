"""`cape train`: learning on action-dependent data, exact resume, the frozen-feature cache, CLI and torchrun."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cape import CapeModel, load_checkpoint, save_checkpoint
from cape.cli import main
from cape.config import CapeConfig
from cape.errors import CapeInputError
from cape.train.config import TrainConfig
from cape.train.frames import FrameSource
from cape.train.trainer import Trainer

TINY = CapeConfig.preset("tiny")
ROOT = Path(__file__).resolve().parents[3]


def read_log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def test_short_run_learns(dot_data: Path, tmp_path: Path) -> None:
    """The dot moves by its actions: loss must fall and in-batch accuracy rise within 150 steps."""
    cfg = TrainConfig(steps=150, n_group=4, group_size=8, lr=3e-3, warmup=10, log_every=1, val_every=10_000,
                      ckpt_every=10_000)
    history = Trainer(TINY, dot_data, tmp_path, cfg, pretrained=False).run(progress=False)
    loss, acc = np.array([r["loss"] for r in history]), np.array([r["accuracy"] for r in history])
    assert len(history) == 150 and np.isfinite(loss).all()
    assert loss[-10:].mean() < loss[:10].mean() - 0.5, (loss[:10].mean(), loss[-10:].mean())
    assert acc[-10:].mean() > acc[:10].mean() + 0.05, (acc[:10].mean(), acc[-10:].mean())
    assert "val_hit1_h1" in history[-1] and f"val_hit1_h{TINY.horizon}" in history[-1]  # validated at the end
    assert {p.name for p in tmp_path.iterdir()} == {"model.safetensors", "train_state.safetensors", "log.jsonl",
                                                    "curve.png"}


class SimulatedKillError(Exception):
    pass


def test_resume_continues_with_the_same_loss(dot_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    n = 6
    cfg = TrainConfig(steps=2 * n, n_group=2, group_size=4, lr=3e-3, warmup=3, log_every=1, val_every=10_000,
                      ckpt_every=n)
    straight = Trainer(TINY, dot_data, tmp_path / "a", cfg, pretrained=False).run(progress=False)

    first = Trainer(TINY, dot_data, tmp_path / "b", cfg, pretrained=False)
    step = first.train_step

    def crash_after_checkpoint() -> dict[str, float]:
        if first.step == n:  # the step-n checkpoint is on disk: die as a killed job would
            raise SimulatedKillError
        return step()

    monkeypatch.setattr(first, "train_step", crash_after_checkpoint)
    with pytest.raises(SimulatedKillError):
        first.run(progress=False)
    resumed = Trainer(TINY, dot_data, tmp_path / "b", cfg, resume=True, pretrained=False)
    assert resumed.step == n
    resumed.run(progress=False)
    log = read_log(tmp_path / "b")
    assert [r["step"] for r in log] == list(range(1, 2 * n + 1))
    got = np.array([r["loss"] for r in log[n:]])
    want = np.array([r["loss"] for r in straight[n:]])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    np.testing.assert_allclose([r["lr"] for r in log[n:]], [r["lr"] for r in straight[n:]], rtol=1e-12)


def test_init_fine_tunes_from_a_checkpoint(dot_data: Path, tmp_path: Path) -> None:
    """--init: the run starts from the checkpoint's weights, config and action statistics, not fresh ones."""
    cfg = TrainConfig(steps=3, n_group=2, group_size=4, lr=3e-3, warmup=1, log_every=1, val_every=10_000,
                      ckpt_every=10_000)
    base = Trainer(TINY, dot_data, tmp_path / "base", cfg, pretrained=False)
    base.run(progress=False)
    src = load_checkpoint(tmp_path / "base" / "model.safetensors")
    src.set_action_stats(torch.tensor([0.5, -0.5]), torch.tensor([2.0, 3.0]))  # not the data's statistics
    init = tmp_path / "init.safetensors"
    save_checkpoint(src, init)
    other = TINY.replace(d_model=64, n_heads=4)  # ignored: the checkpoint brings its own config
    tuned = Trainer(other, dot_data, tmp_path / "tuned", cfg, pretrained=False, init=init)
    assert tuned.model.config == src.config
    for (name, p), q in zip(tuned.model.state_dict().items(), src.state_dict().values(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0, msg=name)
    history = tuned.run(progress=False)
    assert len(history) == 3 and tuned.step == 3  # a fresh schedule from step 0
    after = load_checkpoint(tmp_path / "tuned" / "model.safetensors")
    torch.testing.assert_close(after.action_std, torch.tensor([2.0, 3.0]))
    assert not torch.equal(after.action_proj.weight, src.action_proj.weight)  # it trained


def test_init_with_another_action_space_is_rejected(dot_data: Path, tmp_path: Path) -> None:
    init = tmp_path / "init.safetensors"
    save_checkpoint(CapeModel(TINY.replace(action_dim=3, action_names=("a", "b", "c"))), init)
    with pytest.raises(CapeInputError, match="3-dim actions, the dataset has 2"):
        Trainer(TINY, dot_data, tmp_path / "run", TrainConfig(steps=1), pretrained=False, init=init)


DINO_TINY = CapeConfig(encoder="dinov2", image_size=28, encoder_dim=32, d_model=32, n_heads=2, n_ctx_layers=1,
                       n_dec_layers=1, horizon=3, action_dim=2, action_names=("dx", "dy"), proj_hidden=16,
                       proj_dim=8)


def test_frozen_encoder_features_cached_once(dot_data: Path, tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("transformers")
    from cape.encoders import Dinov2Encoder

    seen: list[int] = []
    original = Dinov2Encoder.forward

    def counting(self: Dinov2Encoder, x: torch.Tensor) -> torch.Tensor:
        seen.append(x.shape[0])
        return original(self, x)

    monkeypatch.setattr(Dinov2Encoder, "forward", counting)
    cfg = TrainConfig(steps=2, n_group=2, group_size=4, lr=1e-3, warmup=1, log_every=1, val_every=10_000)
    trainer = Trainer(DINO_TINY, dot_data, tmp_path, cfg, pretrained=False)
    frames = trainer.ds.num_frames
    assert sum(seen) == frames  # every frame encoded exactly once, up front
    assert trainer.frames.features and trainer.frames.data.shape == (frames, DINO_TINY.num_tokens, 32)
    before = {n: p.clone() for n, p in trainer.model.named_parameters()}
    rec = trainer.train_step()
    trainer.train_step()
    assert sum(seen) == frames  # training steps reuse the cache
    assert np.isfinite(rec["loss"])
    for name, p in trainer.model.named_parameters():
        moved = not torch.equal(before[name], p)
        assert moved != name.startswith("encoder."), name  # the encoder stays frozen, the rest trains


def test_frame_source_resizes_once(dot_data: Path) -> None:
    """A trainable encoder: frames are resized to the model's image size once, kept as uint8."""
    from cape.data import open_dataset
    from cape.model import CapeModel

    model = CapeModel(TINY.replace(image_size=8, conv_channels=(8, 16)))
    src = FrameSource(model, open_dataset(dot_data))
    assert not src.features and src.data.dtype == torch.uint8 and src.data.shape[1:] == (8, 8, 3)
    assert src[torch.tensor([0, 3])].shape == (2, 8, 8, 3)


def test_cli_train_writes_files_and_a_loadable_checkpoint(dot_data: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    args = ["train", "--preset", "tiny", "--data", str(dot_data), "--out", str(out), "--steps", "4",
            "--n-group", "2", "--group-size", "4", "--warmup", "1", "--val-every", "4", "--ckpt-every", "4",
            "--no-pretrained"]
    assert main(args) == 0
    assert "done: step 4" in capsys.readouterr().out
    for name in ("model.safetensors", "log.jsonl", "curve.png", "train_state.safetensors"):
        assert (out / name).is_file(), name
    model = load_checkpoint(out / "model.safetensors")
    assert model.config.name == "tiny" and model.checkpoint_info.metadata["step"] == 4
    assert read_log(out)[-1]["step"] == 4


def test_cli_init_fine_tunes_and_rejects_bad_combinations(dot_data: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    base = ["--data", str(dot_data), "--steps", "2", "--n-group", "2", "--group-size", "4", "--warmup", "1",
            "--val-every", "100", "--ckpt-every", "100", "--no-pretrained"]
    first = tmp_path / "first"
    assert main(["train", "--preset", "tiny", "--out", str(first), *base]) == 0
    init = first / "model.safetensors"
    tuned = tmp_path / "tuned"
    assert main(["train", "--init", str(init), "--out", str(tuned), *base]) == 0  # --preset left at demo
    meta = load_checkpoint(tuned / "model.safetensors").checkpoint_info.metadata
    assert meta["preset"] == "tiny" and meta["init"] == str(init)
    capsys.readouterr()
    assert main(["train", "--init", str(tmp_path / "missing.safetensors"), "--out", str(tmp_path / "x"), *base]) == 2
    err = capsys.readouterr().err
    assert "--init" in err and "no such checkpoint file" in err
    assert main(["train", "--init", str(init), "--no-context-encoder", "--out", str(tmp_path / "y"), *base]) == 2
    assert "cannot be combined with --init" in capsys.readouterr().err


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_two_processes_on_cpu(dot_data: Path, tmp_path: Path) -> None:
    """DistributedDataParallel over gloo: 2 CPU processes train together and rank 0 writes the checkpoint."""
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={free_port()}",
           "-m", "cape.cli", "train", "--preset", "tiny", "--data", str(dot_data), "--out", str(out),
           "--steps", "3", "--n-group", "2", "--group-size", "4", "--warmup", "1", "--val-every", "3",
           "--ckpt-every", "3", "--no-pretrained", "--threads", "1"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    model = load_checkpoint(out / "model.safetensors")
    assert model.checkpoint_info.metadata["step"] == 3
    log = read_log(out)
    assert log[-1]["step"] == 3 and len(log) == 1  # only rank 0 logs


def test_hard_negatives_need_data_an_environment_renders(dot_data: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(steps=1, n_group=2, group_size=4, hard_negatives=True)
    with pytest.raises(CapeInputError, match=r"re-renders frames with a simulator.*cape\.data\.pusht"):
        Trainer(CapeConfig.preset("tiny"), dot_data, tmp_path, cfg, pretrained=False)
