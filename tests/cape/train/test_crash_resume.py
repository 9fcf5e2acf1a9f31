"""The model and its training state stay one consistent pair through kills (issue 12, item 10).

`save()` used to rename the model and the optimizer state one after the other: 3 of 10 kill -9s left the
model a step ahead, and `--resume` went on without a word. The fast tests kill a save at each point between
its writes; the slow one kills a real `cape train` at random moments and resumes it, again and again.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import cape.train.state as state_mod
from cape import CapeModel, load_checkpoint, save_checkpoint
from cape.checkpoint import read_checkpoint_header
from cape.config import CapeConfig
from cape.errors import CheckpointError
from cape.train.config import TrainConfig
from cape.train.run_folder import LOG_FILE, MODEL_FILE, clear_run, trim_log
from cape.train.state import (
    TRAIN_STATE,
    check_resume,
    load_train_state,
    pending_model,
    pending_models,
    read_train_state_meta,
    save_pair,
    save_train_state,
)
from cape.train.trainer import Trainer

TINY = CapeConfig.preset("tiny")
ROOT = Path(__file__).resolve().parents[3]


class SimulatedKillError(Exception):
    pass


def _model_and_opt(seed: int) -> tuple[CapeModel, torch.optim.Optimizer]:
    torch.manual_seed(seed)
    model = CapeModel(TINY)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    opt.step()  # AdamW moments exist, so the state file holds tensors
    return model, opt


def _save(out: Path, seed: int, step: int) -> CapeModel:
    model, opt = _model_and_opt(seed)
    save_pair(model, out / MODEL_FILE, out / TRAIN_STATE, opt, step, [{"step": step}], {"seed": seed})
    return model


def _kill_save(monkeypatch: pytest.MonkeyPatch, after_commit: bool) -> None:
    """The next save dies just before (or just after) its training state is committed, as a kill -9 would."""
    real = state_mod.save_train_state

    def dying(*args: object, **kwargs: object) -> None:
        if after_commit:
            real(*args, **kwargs)
        raise SimulatedKillError

    monkeypatch.setattr(state_mod, "save_train_state", dying)


def _weights(path: Path) -> str:
    return read_checkpoint_header(path)["weights_sha256"]


# --- the pair through a killed save ------------------------------------------------------------------------


def test_a_save_killed_after_its_commit_is_finished_on_resume(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _save(tmp_path, seed=1, step=1)
    _kill_save(monkeypatch, after_commit=True)
    with pytest.raises(SimulatedKillError):
        _save(tmp_path, seed=2, step=2)
    assert _weights(tmp_path / MODEL_FILE) != read_train_state_meta(tmp_path / TRAIN_STATE)["model_weights_sha256"]
    assert check_resume(tmp_path / MODEL_FILE, tmp_path / TRAIN_STATE) == 2
    assert load_checkpoint(tmp_path / MODEL_FILE).checkpoint_info.metadata == {"seed": 2, "step": 2}
    assert pending_models(tmp_path / MODEL_FILE) == []


def test_a_save_killed_before_its_commit_is_dropped_on_resume(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _save(tmp_path, seed=1, step=1)
    before = _weights(tmp_path / MODEL_FILE)
    _kill_save(monkeypatch, after_commit=False)
    with pytest.raises(SimulatedKillError):
        _save(tmp_path, seed=2, step=2)
    assert pending_model(tmp_path / MODEL_FILE, 2).exists()
    assert check_resume(tmp_path / MODEL_FILE, tmp_path / TRAIN_STATE) == 1
    assert _weights(tmp_path / MODEL_FILE) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [MODEL_FILE, TRAIN_STATE]  # the orphan is gone


def test_a_first_save_killed_before_its_commit_starts_afresh(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _kill_save(monkeypatch, after_commit=False)
    with pytest.raises(SimulatedKillError):
        _save(tmp_path, seed=1, step=1)
    assert check_resume(tmp_path / MODEL_FILE, tmp_path / TRAIN_STATE) is None
    assert list(tmp_path.iterdir()) == []


def test_a_pair_written_apart_is_refused_with_the_fix(tmp_path: Path) -> None:
    """As an older CAPE left it: the model of step 2 beside the optimizer state of step 1."""
    model, opt = _model_and_opt(1)
    save_train_state(tmp_path / TRAIN_STATE, opt, 1, [])  # no model_weights_sha256: matched by step
    save_checkpoint(model, tmp_path / MODEL_FILE, metadata={"step": 2})
    with pytest.raises(CheckpointError) as info:
        check_resume(tmp_path / MODEL_FILE, tmp_path / TRAIN_STATE)
    msg = str(info.value)
    assert "optimizer state of step 1" in msg and "a model of step 2" in msg
    assert f"--init {tmp_path / MODEL_FILE}" in msg and "--overwrite" in msg
    save_checkpoint(model, tmp_path / MODEL_FILE, metadata={"step": 1})
    assert check_resume(tmp_path / MODEL_FILE, tmp_path / TRAIN_STATE) == 1  # steps agree: resumable


def test_a_model_with_other_weights_than_its_state_recorded_is_refused(tmp_path: Path) -> None:
    _save(tmp_path, seed=1, step=3)
    save_checkpoint(_model_and_opt(2)[0], tmp_path / MODEL_FILE, metadata={"step": 3})  # same step, other weights
    with pytest.raises(CheckpointError, match="not the one it was saved with"):
        check_resume(tmp_path / MODEL_FILE, tmp_path / TRAIN_STATE)


def test_a_model_without_its_training_state_is_refused(tmp_path: Path) -> None:
    save_checkpoint(_model_and_opt(1)[0], tmp_path / MODEL_FILE, metadata={"step": 5})
    with pytest.raises(CheckpointError, match=f"no {TRAIN_STATE}.*--init"):
        check_resume(tmp_path / MODEL_FILE, tmp_path / TRAIN_STATE)


def test_resume_removes_the_temp_files_killed_saves_left(tmp_path: Path) -> None:
    _save(tmp_path, seed=1, step=1)
    stale = [tmp_path / f".{MODEL_FILE}.k3j2_x.tmp", tmp_path / f".{TRAIN_STATE}.a8b9.tmp",
             tmp_path / f".{pending_model(tmp_path / MODEL_FILE, 7).name}.p0q1.tmp"]
    for path in stale:
        path.write_bytes(b"")  # mkstemp made them, the kill came before anything was written
    keep = [tmp_path / ".other.safetensors.zz.tmp", tmp_path / "notes.tmp"]
    for path in keep:
        path.write_text("not ours")
    assert check_resume(tmp_path / MODEL_FILE, tmp_path / TRAIN_STATE) == 1
    assert not any(p.exists() for p in stale) and all(p.exists() for p in keep)


def test_overwrite_clears_pending_models_and_temp_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _save(tmp_path, seed=1, step=1)
    (tmp_path / f".{TRAIN_STATE}.q1.tmp").write_bytes(b"")
    (tmp_path / f".{pending_model(tmp_path / MODEL_FILE, 9).name}.q2.tmp").write_bytes(b"")
    _kill_save(monkeypatch, after_commit=False)
    with pytest.raises(SimulatedKillError):
        _save(tmp_path, seed=2, step=2)
    clear_run(tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_trim_log_drops_lost_steps_and_a_cut_line(tmp_path: Path) -> None:
    log = tmp_path / LOG_FILE
    log.write_text("".join(json.dumps({"step": s, "loss": 1.0}) + "\n" for s in (10, 20, 30)) + '{"step": 40, "lo')
    trim_log(log, 20)
    assert [json.loads(x)["step"] for x in log.read_text().splitlines()] == [10, 20]
    trim_log(log, 0)
    assert log.read_text() == ""


def test_the_trainer_resumes_a_save_killed_after_its_commit(dot_data: Path, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The window the issue hit: the training state of step 4 is on disk, the model is still of step 2."""
    cfg = TrainConfig(steps=6, n_group=2, group_size=4, lr=3e-3, warmup=1, log_every=1, val_every=10_000,
                      ckpt_every=2)
    first = Trainer(TINY, dot_data, tmp_path, cfg, pretrained=False)
    real, saves = state_mod.save_train_state, []

    def dies_at_step_4(path: Path, opt: torch.optim.Optimizer, step: int, *args: object, **kw: object) -> None:
        real(path, opt, step, *args, **kw)
        saves.append(step)
        if step == 4:
            raise SimulatedKillError

    monkeypatch.setattr(state_mod, "save_train_state", dies_at_step_4)
    with pytest.raises(SimulatedKillError):
        first.run(progress=False)
    assert load_checkpoint(tmp_path / MODEL_FILE).checkpoint_info.metadata["step"] == 2  # the pair is apart
    killed_rewrites = [tmp_path / f".{LOG_FILE}.x1.tmp", tmp_path / ".curve.png.x2.tmp"]  # kills mid-write
    for tmp in killed_rewrites:
        tmp.write_text("cut short")
    resumed = Trainer(TINY, dot_data, tmp_path, cfg, resume=True, pretrained=False)
    assert not any(tmp.exists() for tmp in killed_rewrites)
    assert resumed.step == 4 and resumed.model.checkpoint_info.metadata["step"] == 4
    assert torch.equal(resumed.model.in_proj.weight, first.model.in_proj.weight.detach())


# --- a real process killed at random moments -------------------------------------------------------------------


def _train_command(data: Path, out: Path, steps: int, resume: bool) -> list[str]:
    return [sys.executable, "-m", "cape.cli", "train", "--preset", "tiny", "--data", str(data), "--out", str(out),
            "--steps", str(steps), "--n-group", "2", "--group-size", "4", "--warmup", "1", "--val-every", "100000",
            "--ckpt-every", "1", "--no-pretrained", "--threads", "1", *(["--resume"] if resume else [])]


def _saving_began(out: Path, since: float) -> bool:
    return any(p.stat().st_mtime > since for p in out.glob("*") if p.exists()) if out.exists() else False


def _kill_at_random(cmd: list[str], out: Path, rng: random.Random) -> None:
    """Start `cmd`, wait until it writes into `out` (saves every step), then SIGKILL it a random moment later."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    since = time.time()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not _saving_began(out, since):
        if proc.poll() is not None:
            pytest.fail(f"cape train exited {proc.returncode} before it was killed: {proc.stderr.read()[-2000:]}")
        assert time.monotonic() < deadline, "cape train wrote nothing in 120 s"
        time.sleep(0.02)
    time.sleep(rng.uniform(0.0, 0.4))
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    proc.stderr.close()


def _assert_pair_agrees(out: Path) -> tuple[int | None, bool]:
    """Without touching `out`: the committed state's model (in place, or pending) loads and has its step.

    Returns (step, whether the model was still pending: the window where the old save() disagreed)."""
    if not (out / TRAIN_STATE).exists():
        assert not (out / MODEL_FILE).exists()
        return None, False
    meta = read_train_state_meta(out / TRAIN_STATE)
    step, digest = int(meta["step"]), meta["model_weights_sha256"]
    in_place = (out / MODEL_FILE).exists() and _weights(out / MODEL_FILE) == digest
    path = out / MODEL_FILE if in_place else pending_model(out / MODEL_FILE, step)
    model = load_checkpoint(path).train()
    assert model.checkpoint_info.metadata["step"] == step and _weights(path) == digest
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad])
    assert load_train_state(out / TRAIN_STATE, opt)[0] == step
    return step, not in_place


@pytest.mark.slow
def test_cape_train_killed_at_random_moments_always_resumes_a_consistent_pair(dot_data: Path,
                                                                              tmp_path: Path) -> None:
    out, rng = tmp_path / "run", random.Random(12)
    steps, pending_kills = [], 0
    for i in range(10):
        _kill_at_random(_train_command(dot_data, out, 10_000, resume=i > 0), out, rng)
        step, pending = _assert_pair_agrees(out)
        steps.append(step)
        pending_kills += pending
    saved = [s for s in steps if s is not None]
    assert saved and saved == sorted(saved), steps  # every kill kept (at least) the progress of the one before
    final = saved[-1] + 3
    proc = subprocess.run(_train_command(dot_data, out, final, resume=True), cwd=ROOT, capture_output=True,
                          text=True, timeout=300, check=False, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _assert_pair_agrees(out) == (final, False)
    left = sorted(p.name for p in out.iterdir())
    assert left == sorted([MODEL_FILE, TRAIN_STATE, LOG_FILE, "curve.png"]), left
    logged = [json.loads(x)["step"] for x in (out / LOG_FILE).read_text().splitlines()]
    assert logged == sorted(set(logged)) and logged[-1] == final  # no step logged twice after the trims
    print(f"steps after each kill: {steps}; kills inside the commit window: {pending_kills}")
