"""Checkpoints: bit-exact round trip, atomic writes, and a clear CheckpointError for every bad file."""

from __future__ import annotations

import hashlib
import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import cape.atomic as atomic_mod
import cape.checkpoint as ckpt_mod
from cape import CapeConfig, CapeModel, load_checkpoint, save_checkpoint
from cape.checkpoint import FORMAT_VERSION, file_sha256
from cape.errors import CheckpointError

TINY = CapeConfig.preset("tiny")
DINO_TINY = CapeConfig(encoder="dinov2", image_size=28, encoder_dim=32, d_model=32, n_heads=2, n_ctx_layers=1,
                       n_dec_layers=1, horizon=3, action_dim=2, proj_hidden=16, proj_dim=8)
META = {"steps": 123, "data": "pusht-generated", "figures": {"loss": 0.25, "hit@1": [0.5, 0.6]}}


def _model(cfg: CapeConfig = TINY, seed: int = 0) -> CapeModel:
    torch.manual_seed(seed)
    m = CapeModel(cfg)
    m.set_action_stats(torch.tensor([0.25, -1.5]), torch.tensor([2.0, 0.125]))
    return m


def _header(path) -> dict[str, str]:
    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata())


def _resave(path, *, tensors=None, **meta_changes) -> None:
    """Rewrite a checkpoint's tensors (default: unchanged) with some header entries changed."""
    meta = _header(path)
    meta.update(meta_changes)
    save_file(load_file(str(path)) if tensors is None else tensors, str(path), metadata=meta)


def _frames(b: int, side: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, side, side, 3), dtype=torch.uint8, generator=gen)


def _assert_same_state(a: CapeModel, b: CapeModel) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k].dtype == sb[k].dtype, k
        assert torch.equal(sa[k], sb[k]), k


@pytest.fixture
def saved(tmp_path):
    model = _model()
    path = save_checkpoint(model, tmp_path / "model.safetensors", metadata=META)
    return model, path


# --- round trip -------------------------------------------------------------------------------------------


def test_round_trip_is_bit_exact(saved):
    model, path = saved
    loaded = load_checkpoint(path)
    _assert_same_state(model, loaded)
    assert loaded.config == model.config
    assert torch.equal(loaded.action_mean, torch.tensor([0.25, -1.5]))
    assert torch.equal(loaded.action_std, torch.tensor([2.0, 0.125]))
    assert not loaded.training


def test_round_trip_predictions_identical(saved):
    model, path = saved
    loaded = load_checkpoint(path)
    model.eval()
    imgs = _frames(2, 16, seed=1)
    acts = torch.randn(2, 3, TINY.horizon, TINY.action_dim, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        expected = model.predict(model.context(imgs), acts)
        assert torch.equal(expected, loaded.predict(loaded.context(imgs), acts))


def test_checkpoint_info(saved):
    _, path = saved
    info = load_checkpoint(path).checkpoint_info
    assert info.sha256 == hashlib.sha256(path.read_bytes()).hexdigest() == file_sha256(path)
    assert info.format_version == FORMAT_VERSION
    assert info.metadata == META
    assert info.path == path


def test_save_returns_path_and_creates_parents(tmp_path):
    target = tmp_path / "a" / "b" / "m.safetensors"
    assert save_checkpoint(_model(), str(target)) == target
    assert target.is_file()
    assert load_checkpoint(target).checkpoint_info.metadata == {}


def test_file_is_plain_safetensors_with_json_header(saved):
    _, path = saved
    meta = _header(path)
    assert meta["format"] == "cape-checkpoint"
    assert meta["format_version"] == str(FORMAT_VERSION)
    assert CapeConfig.from_dict(json.loads(meta["config"])) == TINY
    assert json.loads(meta["metadata"]) == META


# --- atomic writes ----------------------------------------------------------------------------------------


def test_save_leaves_no_temp_files(saved, tmp_path):
    _, path = saved
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_save_replaces_existing_file(tmp_path):
    path = tmp_path / "model.safetensors"
    path.write_bytes(b"old junk that is not a checkpoint")
    save_checkpoint(_model(seed=1), path)
    _assert_same_state(_model(seed=1), load_checkpoint(path))
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    save_checkpoint(_model(seed=2), path, metadata={"round": 2})  # over a real checkpoint too
    loaded = load_checkpoint(path)
    _assert_same_state(_model(seed=2), loaded)
    assert loaded.checkpoint_info.metadata == {"round": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_failed_save_keeps_old_file_and_no_temp(saved, tmp_path, monkeypatch):
    _, path = saved
    before = path.read_bytes()

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(atomic_mod, "save_file", broken)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(_model(seed=3), path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


# --- bad files ----------------------------------------------------------------------------------------------


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.safetensors")


@pytest.mark.parametrize("keep", ["half", 4, 0])
def test_truncated_file(saved, keep):
    _, path = saved
    data = path.read_bytes()
    n = len(data) // 2 if keep == "half" else keep
    path.write_bytes(data[:n])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(path)


def test_truncated_inside_header(saved):
    _, path = saved
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    path.write_bytes(data[: 8 + n // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(path)


def test_wrong_format_version(saved):
    _, path = saved
    _resave(path, format_version="2")
    with pytest.raises(CheckpointError, match="format version") as info:
        load_checkpoint(path)
    assert "2" in str(info.value) and str(FORMAT_VERSION) in str(info.value)


def test_non_cape_safetensors(tmp_path):
    path = tmp_path / "other.safetensors"
    save_file({"weight": torch.zeros(3, 3)}, str(path))
    with pytest.raises(CheckpointError, match="not a CAPE checkpoint"):
        load_checkpoint(path)
    save_file({"weight": torch.zeros(3, 3)}, str(path), metadata={"format": "pt"})
    with pytest.raises(CheckpointError, match="not a CAPE checkpoint"):
        load_checkpoint(path)


def test_not_a_safetensors_file(tmp_path):
    path = tmp_path / "random.safetensors"
    path.write_bytes(b"PK\x03\x04 this is a zip file, or a pickle, or anything else" * 10)
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_checkpoint(path)


def test_header_not_json(tmp_path):
    path = tmp_path / "bad.safetensors"
    path.write_bytes(struct.pack("<Q", 16) + b"{not json at all" + b"\0" * 64)
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(path)


def test_flipped_byte_in_tensor_data(saved):
    _, path = saved
    data = bytearray(path.read_bytes())
    (n,) = struct.unpack("<Q", data[:8])
    pos = 8 + n + (len(data) - 8 - n) // 2  # middle of the tensor data
    data[pos] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupt") as info:
        load_checkpoint(path)
    assert "sha256" in str(info.value)


def test_flipped_last_byte(saved):
    _, path = saved
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(path)


def test_config_does_not_match_weights(saved):
    _, path = saved
    config = json.loads(_header(path)["config"])
    config["d_model"] = 64  # still a valid config (64 % n_heads == 0), but not these weights
    _resave(path, config=json.dumps(config))
    with pytest.raises(CheckpointError, match="do not match") as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert "stored config" in msg
    assert "sha256" not in msg  # a mismatch, not corruption


def test_missing_tensor_reported(saved):
    _, path = saved
    tensors = load_file(str(path))
    del tensors["action_proj.weight"]
    # keep the digest consistent so the file is a well-formed (but incomplete) checkpoint
    _resave(path, tensors=tensors, weights_sha256=ckpt_mod._weights_digest(tensors))
    with pytest.raises(CheckpointError, match="do not match") as info:
        load_checkpoint(path)
    assert "action_proj.weight" in str(info.value)


def test_invalid_stored_config(saved):
    _, path = saved
    config = json.loads(_header(path)["config"])
    config["n_heads"] = 5  # d_model 32 not divisible
    _resave(path, config=json.dumps(config))
    with pytest.raises(CheckpointError, match="config is invalid"):
        load_checkpoint(path)


def test_unknown_config_field(saved):
    _, path = saved
    config = json.loads(_header(path)["config"])
    config["future_option"] = True
    _resave(path, config=json.dumps(config))
    with pytest.raises(CheckpointError, match="future_option"):
        load_checkpoint(path)


def test_a_folder_is_named_a_folder(tmp_path):
    with pytest.raises(CheckpointError, match="is a folder, not a checkpoint file") as info:
        load_checkpoint(tmp_path)
    assert "does not exist" not in str(info.value)
    assert str(tmp_path / "model.safetensors") in str(info.value)  # the hint names the run's model file


# --- headers that claim more than the file holds (issue 12, item 8) ----------------------------------------

_LOAD_AND_MEASURE = """
import json, sys, time
from cape import load_checkpoint
from cape.errors import CheckpointError

def hwm_kib():
    line = next(x for x in open("/proc/self/status") if x.startswith("VmHWM:"))
    return int(line.split()[1])

load_checkpoint(sys.argv[1])  # a sound checkpoint first: lazy imports and allocator pools are in place
before, t0 = hwm_kib(), time.perf_counter()
try:
    load_checkpoint(sys.argv[2])
    error = None
except CheckpointError as exc:
    error = str(exc)
print(json.dumps({"seconds": time.perf_counter() - t0, "grew_mib": (hwm_kib() - before) / 1024, "error": error}))
"""


def _forge(path, **config_changes) -> None:
    config = json.loads(_header(path)["config"])
    config.update(config_changes)
    _resave(path, config=json.dumps(config))


def test_a_config_claiming_a_huge_model_is_refused_before_allocating(saved):
    """d_model 4096 over tiny weights: ~740M parameters (3 GB) if allocated; refused from the header instead."""
    _, path = saved
    forged = path.with_name("forged.safetensors")
    forged.write_bytes(path.read_bytes())
    _forge(forged, d_model=4096)
    proc = subprocess.run([sys.executable, "-c", _LOAD_AND_MEASURE, str(path), str(forged)], capture_output=True,
                          text=True, timeout=120, check=True)
    result = json.loads(proc.stdout.splitlines()[-1])
    assert result["error"] is not None and "do not match the stored config" in result["error"]
    assert "in_proj.weight: file (32, 16) vs config (4096, 16)" in result["error"]  # says what disagrees
    assert "738,665,516" in result["error"]  # and how much more the config claims than the file holds
    assert result["seconds"] < 2.0, result  # a full build took 11 s (issue 12)
    assert result["grew_mib"] < 50, result  # the peak RSS stays where it was (a full build: +2800 MiB)


def test_a_config_claiming_a_million_layers_is_refused_at_once(saved):
    _, path = saved
    _forge(path, n_dec_layers=10**6)
    t0 = time.perf_counter()
    with pytest.raises(CheckpointError, match="asks for 1000003 layers, the file holds only"):
        load_checkpoint(path)
    assert time.perf_counter() - t0 < 2.0


def test_a_tensor_shape_larger_than_its_bytes_is_corrupt(saved):
    """The header's shapes are what the size check trusts, so each must fill exactly its byte range."""
    _, path = saved
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    header["in_proj.weight"]["shape"] = [4096, 16]
    raw = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(raw)) + raw + data[8 + n:])
    with pytest.raises(CheckpointError, match=r"corrupt: tensor 'in_proj.weight' of shape \[4096, 16\]"):
        load_checkpoint(path)


# --- frozen encoder -----------------------------------------------------------------------------------------


def test_dinov2_with_frozen_encoder_round_trip(tmp_path):
    model = _model(DINO_TINY, seed=4)
    path = save_checkpoint(model, tmp_path / "dino.safetensors", include_frozen_encoder=True)
    assert any(k.startswith("encoder.") for k in load_file(str(path)))
    loaded = load_checkpoint(path, pretrained_encoder=False)
    _assert_same_state(model, loaded)
    assert loaded.config == DINO_TINY
    assert all(not p.requires_grad for p in loaded.encoder.parameters())
    imgs = _frames(1, 28, seed=5)
    model.eval()
    with torch.no_grad():
        assert torch.equal(model.context(imgs).tokens, loaded.context(imgs).tokens)


def test_dinov2_frozen_encoder_not_stored_by_default(tmp_path):
    model = _model(DINO_TINY, seed=6)
    path = save_checkpoint(model, tmp_path / "dino.safetensors")
    assert not any(k.startswith("encoder.") for k in load_file(str(path)))
    loaded = load_checkpoint(path, pretrained_encoder=False)  # random encoder, stored dynamics
    sa, sb = model.state_dict(), loaded.state_dict()
    for k in sa:
        if not k.startswith("encoder."):
            assert torch.equal(sa[k], sb[k]), k


def test_committed_state_head_checkpoint_loads_and_plans_in_state_space() -> None:
    """checkpoints/pusht_state_head_kp5.safetensors (issue 11's keypoint state-head model) stays loadable."""
    from cape.plan.cem import CEMConfig, goal_tokens, plan

    path = Path(__file__).resolve().parents[2] / "checkpoints" / "pusht_state_head_kp5.safetensors"
    model = load_checkpoint(path).eval()
    assert model.config.state_features[-2:] == ("stem_tip_x", "stem_tip_y")
    frames = torch.full((1, 96, 96, 3), 240, dtype=torch.uint8)
    with torch.no_grad():
        ctx = model.context(frames)
        goal = goal_tokens(model, ctx, "state")
    actions, info = plan(model, ctx, goal, CEMConfig(horizon=2, samples=8, elites=2, iterations=1, space="state"),
                         seeds=[0])
    assert actions.shape == (1, 2, 2) and torch.isfinite(info.cost).all()
