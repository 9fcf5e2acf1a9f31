"""write_text_atomic: the target is replaced whole or not at all, and no temp file stays behind."""

import os

import pytest

from cape.atomic import remove_stale_temps, write_text_atomic


def test_writes_and_replaces(tmp_path):
    target = tmp_path / "out" / "r.json"  # the folder is created
    write_text_atomic(target, "first")
    write_text_atomic(target, "second")
    assert target.read_text() == "second"
    assert sorted(p.name for p in target.parent.iterdir()) == ["r.json"]


def test_a_failed_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "r.json"
    write_text_atomic(target, "old")
    with pytest.raises(UnicodeEncodeError):
        write_text_atomic(target, "new \ud800")  # a lone surrogate cannot be written as UTF-8
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]


def test_the_file_gets_the_usual_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        path = write_text_atomic(tmp_path / "r.json", "{}")
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0600


def test_remove_stale_temps_removes_only_the_targets_temp_files(tmp_path):
    """A kill -9 between mkstemp and the rename leaves `.NAME.XXXX.tmp` behind (issue 12: three 0-byte ones)."""
    ours = [tmp_path / ".r.json.abc123.tmp", tmp_path / ".r.json.x.tmp"]
    others = [tmp_path / "r.json", tmp_path / ".q.json.abc.tmp", tmp_path / ".r.json.tmp", tmp_path / "r.json.a.tmp"]
    for path in ours + others:
        path.write_bytes(b"")
    assert remove_stale_temps(tmp_path, "r.json") == sorted(ours)
    assert not any(p.exists() for p in ours) and all(p.exists() for p in others)
    (tmp_path / ".m.step-3.st.k.tmp").write_bytes(b"")
    assert [p.name for p in remove_stale_temps(tmp_path, "m.step-*.st")] == [".m.step-3.st.k.tmp"]


_SAVE = ("import sys, torch; from cape.atomic import save_safetensors_atomic; "
         "save_safetensors_atomic({'b': torch.arange(6.0), 'a': torch.ones(2, 3)}, sys.argv[1], "
         "{f'key{i}': str(i) * i for i in range(12)})")


def test_the_same_tensors_and_metadata_give_the_same_bytes_in_every_process(tmp_path):
    import json
    import struct
    import subprocess
    import sys

    from safetensors import safe_open

    paths = [tmp_path / f"{i}.safetensors" for i in range(3)]
    for path in paths:  # separate processes: safetensors' own metadata order changes with the process
        subprocess.run([sys.executable, "-c", _SAVE, str(path)], check=True)
    assert len({p.read_bytes() for p in paths}) == 1
    raw = paths[0].read_bytes()
    header = json.loads(raw[8:8 + struct.unpack("<Q", raw[:8])[0]])
    assert list(header["__metadata__"]) == sorted(header["__metadata__"])
    with safe_open(str(paths[0]), "pt") as f:
        assert f.metadata() == {f"key{i}": str(i) * i for i in range(12)}
        assert f.get_tensor("a").tolist() == [[1.0] * 3] * 2
