"""The files of one training run (`cape train --out DIR`), and the rules that keep two runs apart.

A second run into the same folder would replace the model and append its steps to the first run's log:
it has to say which it means (`--resume` to continue, `--overwrite` to start afresh).
"""

from __future__ import annotations

import json
from pathlib import Path

from cape.atomic import remove_stale_temps, write_text_atomic
from cape.errors import CapeInputError, DatasetError
from cape.train.state import TRAIN_STATE, remove_pending_models

MODEL_FILE = "model.safetensors"
LOG_FILE = "log.jsonl"
CURVE_FILE = "curve.png"
RUN_FILES = (MODEL_FILE, LOG_FILE, TRAIN_STATE, CURVE_FILE)


def existing_run(out: Path) -> list[str]:
    """The files of an earlier run in `out` (a model or a log is a run); [] for a new or empty folder."""
    found = [name for name in RUN_FILES if (out / name).exists()]
    return found if {MODEL_FILE, LOG_FILE} & set(found) else []


def check_out(out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse to train into an earlier run's folder unless told to continue it or to replace it."""
    found = existing_run(out)
    if found and not (resume or overwrite):
        raise CapeInputError(f"--out {out} already holds a run ({', '.join(found)}): pass --resume to continue "
                             "it, --overwrite to replace it and start its log afresh, or choose another --out", "out")


def clear_run(out: Path) -> None:
    """`--overwrite`: remove the earlier run's files (called once the new run is set up, so a bad flag keeps them),
    with what its interrupted saves left (pending models, temp files)."""
    remove_pending_models(out / MODEL_FILE)
    for name in RUN_FILES:
        remove_stale_temps(out, name)
        (out / name).unlink(missing_ok=True)


def trim_log(path: Path, step: int) -> None:
    """`--resume` from `step`: drop the log lines of steps after it (a killed run logged them, then lost them),
    and a last line cut short by the kill, so the resumed run's lines follow on without repeats."""
    if not path.exists():
        return
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    kept = [line.rstrip("\n") + "\n" for line in lines if (logged := _logged_step(line)) is not None and logged <= step]
    if kept != lines:
        write_text_atomic(path, "".join(kept))


def _logged_step(line: str) -> int | None:
    try:
        return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return None


def check_data(path: Path) -> None:
    """`--data` must be a native dataset file; a folder gets the command that makes one from it."""
    if not path.is_dir():
        return
    if (path / "meta" / "info.json").is_file():
        raise DatasetError(f"--data {path} is a folder holding a LeRobot dataset, not a native dataset file "
                           f"(fix: `cape data lerobot {path} --out FILE.safetensors`, then --data FILE.safetensors)")
    raise DatasetError(f"--data {path} is a folder, not a native dataset file (fix: pass a .safetensors file, "
                       "e.g. one made by `cape data pusht --out FILE.safetensors` or `cape data lerobot`)")
