"""Import a local LeRobot v3 dataset folder into CAPE's native format (pyarrow + PyAV, no lerobot package).

Layout read (LeRobot `codebase_version` v3.0):
    meta/info.json                               fps, features (cameras have dtype "video"), path templates
    data/chunk-XXX/file-YYY.parquet              one row per frame: episode_index, frame_index, timestamp,
                                                 index, the action column (a list per row), optional state
    videos/<camera>/chunk-XXX/file-YYY.mp4       several episodes back to back in one mp4
    meta/episodes/chunk-XXX/file-YYY.parquet     per episode: videos/<camera>/{chunk_index, file_index,
                                                 from_timestamp, to_timestamp}

Where meta/episodes is present, frame j of an episode is the video frame nearest to
`from_timestamp + timestamp_j` in that episode's video file (LeRobot's own lookup). Where it is absent, each
data file is assumed to have one video file with the same chunk/file index, holding its rows' frames in order.

Action convention: LeRobot's `action` of row t is the command issued at frame t, so it becomes the native
action t, which leads from frame t to frame t + 1. With `stride` s > 1 every s-th frame is kept and the action
of the *first* frame of each window is kept, not the sum over it: most LeRobot datasets (DROID included)
record absolute targets (joint or end-effector positions), for which a sum has no meaning. Relative-action
datasets imported with s > 1 should be re-derived from the state instead.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from cape.data.format import DatasetMeta, write_dataset
from cape.errors import DatasetError
from cape.progress import progress_bar

_CHUNK_FILE = re.compile(r"chunk-(\d+)[/\\]file-(\d+)\.parquet$")
DEFAULT_STATE_KEY = "observation.state"  # LeRobot's name for the robot's own state (lerobot/pusht: the pusher xy)
ACTION_KINDS = ("relative", "absolute")  # `--actions`: what an action is, which LeRobot does not record
CONVERTER = "python -m lerobot.datasets.v30.convert_dataset_v21_to_v30 --repo-id=REPO --root=DIR"


@dataclass(frozen=True)
class LeRobotImport:
    root: str | Path  # folder holding meta/info.json
    camera: str | None = None  # video feature key, e.g. "observation.images.top"; None = the first
    action_key: str = "action"
    # the state column; the default is taken where the dataset has it (else no state); None = no state stored
    state_key: str | None = DEFAULT_STATE_KEY
    image_size: int = 96  # frames are resized to image_size x image_size
    stride: int = 1  # keep every stride-th frame (and the first action of each window)
    max_episodes: int | None = None  # import only the first N episodes (by episode_index)
    actions: str | None = None  # "relative" (a move from the current pose) or "absolute" (a target); None = unknown

    def __post_init__(self) -> None:
        if self.image_size < 8 or self.stride < 1:
            raise ValueError(f"image_size={self.image_size} must be >= 8 and stride={self.stride} >= 1")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ValueError(f"max_episodes={self.max_episodes}: must be >= 1 or None")
        if self.actions not in (None, *ACTION_KINDS):
            raise ValueError(f"actions={self.actions!r}: expected one of {ACTION_KINDS}")


@dataclass
class _Episode:
    index: int
    data_file: Path
    rows: np.ndarray  # (T,) row positions in data_file, in frame order
    timestamps: np.ndarray  # (T,) seconds from the episode start
    actions: np.ndarray  # (T, A) float32
    state: np.ndarray | None  # (T, S) float32


def import_lerobot(spec: LeRobotImport, out: str | Path) -> dict[str, Any]:
    """Read `spec.root` and write a native dataset to `out`; returns {episodes, frames, camera, skipped}.

    Episodes with fewer than 2 frames after striding are skipped (and counted).
    """
    root = Path(spec.root)
    info = _read_info(root)
    camera = _pick_camera(info, spec.camera, root)
    spec = replace(spec, state_key=_pick_state(info, spec.state_key))
    episodes = _read_episodes(root, spec, float(info.get("fps", 10.0)))
    reader = _FrameReader(root, info, camera, spec.image_size)
    frames, actions, states, ends, skipped = [], [], [], [], 0
    for ep in progress_bar(episodes, desc="lerobot episodes", unit="ep"):  # DROID-sized imports take hours
        keep = slice(None, None, spec.stride)
        f, a = reader.frames(ep)[keep], ep.actions[keep]
        if len(f) < 2:  # a native episode needs a transition; too short after striding
            skipped += 1
            continue
        frames.append(f)
        actions.append(a)
        if ep.state is not None:
            states.append(ep.state[keep])
        ends.append(len(f) + (ends[-1] if ends else 0))
    if not frames:
        raise DatasetError(f"{root}: no episode has >= 2 frames at stride {spec.stride}; nothing to import")
    state = np.concatenate(states) if states else None
    meta = DatasetMeta(action_names=_feature_names(info, spec.action_key, actions[0].shape[1], "a"),
                       action_units=f"as recorded in LeRobot column {spec.action_key!r}",
                       fps=float(info.get("fps", 10.0)) / spec.stride, frame_stride=spec.stride,
                       action_relative=None if spec.actions is None else spec.actions == "relative",
                       **_action_bounds(root, spec.action_key, actions[0].shape[1]),
                       info={"source": "lerobot", "root": str(root), "camera": camera,
                             "action_key": spec.action_key, "state_key": spec.state_key,
                             "codebase_version": info.get("codebase_version"),
                             "stride_actions": "first action of each stride window",
                             **_state_info(info, spec.state_key, state)})
    write_dataset(out, np.concatenate(frames), np.concatenate(actions), np.asarray(ends), meta, state=state)
    return {"episodes": len(ends), "frames": int(ends[-1]), "camera": camera, "skipped": skipped,
            "state_key": spec.state_key, "state_names": meta.info.get("state_names", []),
            "actions": spec.actions}


# --- metadata -----------------------------------------------------------------------------------------------


def _read_info(root: Path) -> dict[str, Any]:
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise DatasetError(f"{root} is not a LeRobot dataset: {path} is missing")
    try:
        info = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path} is not valid JSON: {exc}") from exc
    if not isinstance(info.get("features"), dict):
        raise DatasetError(f"{path} has no 'features' mapping")
    return info


def _action_bounds(root: Path, key: str, dim: int) -> dict[str, tuple[float, ...]]:
    """meta/stats.json's min/max of the action column as `DatasetMeta` fields; {} where it has none."""
    path = root / "meta" / "stats.json"
    if not path.is_file():
        return {}
    try:
        stats = json.loads(path.read_text()).get(key, {})
    except (OSError, json.JSONDecodeError, AttributeError) as exc:
        raise DatasetError(f"{path} is not valid JSON with one entry per feature: {exc}") from exc
    try:
        low, high = (np.ravel(np.asarray(stats.get(k, []), dtype=np.float64)) for k in ("min", "max"))
    except (TypeError, ValueError):
        return {}
    if low.shape != (dim,) or high.shape != (dim,) or not np.isfinite(np.r_[low, high]).all():
        return {}  # absent or not one finite value per dimension: the trainer uses the data's range
    return {"action_low": tuple(low.tolist()), "action_high": tuple(high.tolist())}


def _pick_camera(info: dict[str, Any], camera: str | None, root: Path) -> str:
    cameras = [k for k, v in info["features"].items() if isinstance(v, dict) and v.get("dtype") == "video"]
    if not cameras:
        raise DatasetError(f"{root}: meta/info.json declares no video features (dtype 'video'); "
                           "image-only (dtype 'image') datasets are not supported")
    if camera is None:
        return cameras[0]
    if camera not in cameras:
        raise DatasetError(f"{root}: camera {camera!r} not found; available video keys: {cameras}")
    return camera


def _feature_names(info: dict[str, Any], key: str, dim: int, prefix: str) -> tuple[str, ...]:
    """Names from features[key]['names'] where they list one name per dimension (a list, or LeRobot's
    {"motors": [...]}), else prefix0..prefix{dim-1}."""
    names = info["features"].get(key, {}).get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == dim and all(isinstance(n, str) for n in names):
        return tuple(names)
    return tuple(f"{prefix}{i}" for i in range(dim))


def _pick_state(info: dict[str, Any], key: str | None) -> str | None:
    """The state column to import: `key` where the dataset declares it; the default key where it is absent
    means no state (a dataset without one); any other absent key is an error naming the features."""
    if key is None or key in info["features"]:
        return key
    if key == DEFAULT_STATE_KEY:
        return None
    raise DatasetError(f"state column {key!r} is not among the dataset's features {sorted(info['features'])}: "
                       "pass one of them as --state-key, or --no-state")


def _state_info(info: dict[str, Any], key: str | None, state: np.ndarray | None) -> dict[str, Any]:
    """The dataset's state names (`cape.state` reads them: an "angle" becomes sin/cos), and whose state it is."""
    if key is None or state is None:
        return {}
    # LeRobot records the robot's own state (joints, gripper, end effector), no object poses
    return {"state_names": list(_feature_names(info, key, state.shape[1], "state_")), "state_view": "agent"}


def _read_episode_meta(root: Path) -> dict[int, dict[str, Any]] | None:
    """meta/episodes rows by episode_index, or None where the folder is absent."""
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        return None
    import pyarrow.parquet as pq

    rows: dict[int, dict[str, Any]] = {}
    for f in files:
        for row in _read_parquet(pq, f).to_pylist():
            rows[int(row["episode_index"])] = row
    return rows


# --- per-frame data -----------------------------------------------------------------------------------------


def _read_episodes(root: Path, spec: LeRobotImport, fps: float) -> list[_Episode]:
    import pyarrow.parquet as pq

    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files and list((root / "data").glob("chunk-*/episode_*.parquet")):
        raise DatasetError(f"{root} is a LeRobot v2.x dataset (one data/chunk-*/episode_*.parquet per episode; "
                           "`pip install lerobot` beside torch 2.13 gives 0.3.2, which writes it): CAPE reads v3.0. "
                           f"Convert it with lerobot >= 0.4: {CONVERTER}")
    if not files:
        raise DatasetError(f"{root}: no data files data/chunk-*/file-*.parquet")
    episodes: dict[int, _Episode] = {}
    for f in files:
        for ep in _split_file(_read_parquet(pq, f), f, spec, fps):
            episodes[ep.index] = ep
    chosen = sorted(episodes)[: spec.max_episodes]
    return [episodes[i] for i in chosen]


def _read_parquet(pq: Any, path: Path) -> Any:
    try:
        return pq.read_table(path)
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError... for a damaged file
        raise DatasetError(f"{path} is not a readable parquet file: {exc}") from exc


def _split_file(table: Any, path: Path, spec: LeRobotImport, fps: float) -> Iterator[_Episode]:
    """One data file's rows, grouped by episode and sorted by frame_index."""
    columns = table.column_names
    for key in (spec.action_key, spec.state_key, "episode_index"):
        if key is not None and key not in columns:
            raise DatasetError(f"{path}: column {key!r} not found; available columns: {columns}")
    ep_index = table.column("episode_index").to_numpy()
    has_index = "frame_index" in columns
    frame_index = table.column("frame_index").to_numpy() if has_index else np.arange(len(table))
    actions = _matrix(table.column(spec.action_key))
    state = _matrix(table.column(spec.state_key)) if spec.state_key else None
    stamps = (table.column("timestamp").to_numpy().astype(np.float64) if "timestamp" in columns
              else frame_index / fps)  # LeRobot timestamps are frame_index / fps from the episode start
    for e in np.unique(ep_index):
        rows = np.flatnonzero(ep_index == e)
        rows = rows[np.argsort(frame_index[rows], kind="stable")]
        yield _Episode(int(e), path, rows, stamps[rows], actions[rows],
                       None if state is None else state[rows])


def _matrix(column: Any) -> np.ndarray:
    """A pyarrow column of lists (or scalars) -> (N, D) float32."""
    arr = column.combine_chunks()
    if hasattr(arr, "flatten") and hasattr(arr.type, "value_type"):  # list / fixed-size list
        flat = arr.flatten().to_numpy(zero_copy_only=False)
        return flat.astype(np.float32).reshape(len(arr), -1)
    return arr.to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(arr), 1)


# --- video --------------------------------------------------------------------------------------------------


class _FrameReader:
    """Finds and decodes one camera's frames for each episode."""

    def __init__(self, root: Path, info: dict[str, Any], camera: str, size: int) -> None:
        self.root, self.camera, self.fps = root, camera, float(info.get("fps", 10.0))
        self.template = info.get("video_path",
                                 "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
        self.video_meta = _read_episode_meta(root)
        self.videos = _VideoCache(size)

    def frames(self, ep: _Episode) -> np.ndarray:
        """(T, S, S, 3) uint8 frames of one episode, one per data row."""
        if self.video_meta is None:
            match = _CHUNK_FILE.search(str(ep.data_file))
            if match is None:
                raise DatasetError(f"{ep.data_file}: cannot tell its chunk/file index to find its video")
            path = self._path(int(match[1]), int(match[2]))
            return _rows_in_order(self.videos.get(path)[1], ep, path)
        prefix = f"videos/{self.camera}/"
        row = self.video_meta.get(ep.index)
        if row is None or f"{prefix}from_timestamp" not in row:
            raise DatasetError(f"{self.root}: meta/episodes has no video entry for episode {ep.index}, "
                               f"camera {self.camera}")
        path = self._path(int(row[f"{prefix}chunk_index"]), int(row[f"{prefix}file_index"]))
        times, frames = self.videos.get(path)
        wanted = float(row[f"{prefix}from_timestamp"]) + ep.timestamps
        idx = _nearest(times, wanted)
        gap = np.abs(times[idx] - wanted)
        if (gap > 0.5 / self.fps).any():  # more than half a frame away: the index and the video disagree
            bad = int(np.argmax(gap > 0.5 / self.fps))
            raise DatasetError(f"{path}: episode {ep.index} frame {bad} wants t = {wanted[bad]:.3f} s, "
                               f"the nearest video frame is at {times[idx[bad]]:.3f} s "
                               "(is the video shorter than the data?)")
        return frames[idx]

    def _path(self, chunk: int, file: int) -> Path:
        return self.root / self.template.format(video_key=self.camera, chunk_index=chunk, file_index=file)


def _nearest(times: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Index of the time in sorted `times` nearest to each of `wanted`."""
    if len(times) == 1:
        return np.zeros(len(wanted), np.int64)
    idx = np.clip(np.searchsorted(times, wanted), 1, len(times) - 1)
    left_closer = np.abs(wanted - times[idx - 1]) <= np.abs(times[idx] - wanted)
    return np.where(left_closer, idx - 1, idx)


def _rows_in_order(frames: np.ndarray, ep: _Episode, path: Path) -> np.ndarray:
    """Without meta/episodes: video frame i belongs to row i of the data file."""
    if int(ep.rows.max()) >= len(frames):
        raise DatasetError(f"{path}: {len(frames)} video frames, but episode {ep.index} needs row "
                           f"{int(ep.rows.max())} of {ep.data_file}")
    return frames[ep.rows]


class _VideoCache:
    """Decodes one mp4 at a time (episodes of one file are usually consecutive), frames already resized."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.path: Path | None = None
        self.value: tuple[np.ndarray, np.ndarray] | None = None

    def get(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        if path != self.path or self.value is None:
            self.value, self.path = decode_video(path, self.size), path
        return self.value


def decode_video(path: Path, size: int) -> tuple[np.ndarray, np.ndarray]:
    """All frames of a video file: times (F,) in seconds and frames (F, size, size, 3) uint8."""
    import av
    from PIL import Image

    if not path.is_file():
        raise DatasetError(f"video file {path} is missing")
    times, frames = [], []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            rate = float(stream.average_rate or 1.0)
            for frame in container.decode(stream):
                times.append(frame.time if frame.time is not None else len(times) / rate)  # seconds
                img = frame.to_image().convert("RGB").resize((size, size), Image.Resampling.BILINEAR)
                frames.append(np.asarray(img, dtype=np.uint8))
    except (av.error.FFmpegError, OSError, IndexError) as exc:
        raise DatasetError(f"video file {path} is unreadable: {exc}") from exc
    if not frames:
        raise DatasetError(f"video file {path} holds no frames")
    order = np.argsort(times, kind="stable")  # decode order can differ from presentation order
    return np.asarray(times)[order], np.stack(frames)[order]
