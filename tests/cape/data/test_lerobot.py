"""`import_lerobot` on a small LeRobot-v3-layout dataset written here (parquet + mp4 through PyAV)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")

from cape.cli import main  # noqa: E402 - after the importorskips
from cape.data import open_dataset  # noqa: E402
from cape.data.lerobot import LeRobotImport, import_lerobot  # noqa: E402
from cape.errors import DatasetError  # noqa: E402

CAMERAS = ("observation.images.top", "observation.images.wrist")
LENGTHS = (10, 9, 11)
FPS = 10
STATS_LOW, STATS_HIGH = [-1.0, -2.0, -3.0], [4.0, 12.0, 6.0]  # meta/stats.json's action min / max
W, H = 64, 48  # not square: the importer resizes to image_size x image_size


def colour(g: int, camera: int = 0) -> np.ndarray:
    """A distinct solid colour for global frame g (and camera), far apart in RGB for neighbouring g."""
    return np.array([(37 * g + 80 * camera) % 256, (91 * g) % 256, (151 * g + 40 * camera) % 256], np.uint8)


def write_mp4(path: Path, colours: list[np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=FPS)
        s.width, s.height, s.pix_fmt, s.bit_rate = W, H, "yuv420p", 4_000_000
        for col in colours:
            frame = av.VideoFrame.from_ndarray(np.broadcast_to(col, (H, W, 3)).copy(), format="rgb24")
            for packet in s.encode(frame):
                c.mux(packet)
        for packet in s.encode():
            c.mux(packet)


def action_of(ep: int, t: int) -> list[float]:
    return [float(ep), float(t), 0.5 * t]


def write_lerobot(root: Path, episodes_meta: bool = True, files: tuple[tuple[int, ...], ...] = ((0, 1, 2),),
                  state_names: object = None) -> None:
    """`files` groups episodes into data files (and their videos): file i holds episodes files[i]."""
    info = {"codebase_version": "v3.0", "fps": FPS, "total_episodes": len(LENGTHS),
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": {**{k: {"dtype": "video", "shape": [3, H, W], "names": ["c", "h", "w"]} for k in CAMERAS},
                         "action": {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
                         "observation.state": {"dtype": "float32", "shape": [2], "names": state_names}}}
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    # Wider than the actions (max [2, 10, 5]): the contract's bounds must come from here, not the data.
    (root / "meta" / "stats.json").write_text(json.dumps({"action": {"min": STATS_LOW, "max": STATS_HIGH}}))
    starts = np.concatenate([[0], np.cumsum(LENGTHS)])
    ep_rows = []
    for file_index, eps in enumerate(files):
        rows: dict[str, list] = {k: [] for k in ("episode_index", "frame_index", "timestamp", "index", "action",
                                                  "observation.state")}
        for cam in range(len(CAMERAS)):
            colours, t0 = [], 0.0
            for e in eps:
                n = LENGTHS[e]
                if cam == 0:
                    ep_rows.append(_episode_row(e, file_index, t0, n, starts))
                colours += [colour(int(starts[e]) + t, cam) for t in range(n)]
                t0 += n / FPS
            write_mp4(root / "videos" / CAMERAS[cam] / "chunk-000" / f"file-{file_index:03d}.mp4", colours)
        for e in eps:
            for t in range(LENGTHS[e]):
                for k, v in zip(rows, (e, t, t / FPS, int(starts[e]) + t, action_of(e, t), [t, -t]), strict=True):
                    rows[k].append(v)
        path = root / "data" / "chunk-000" / f"file-{file_index:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(rows), path)
    if episodes_meta:
        path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
        path.parent.mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(ep_rows), path)


def _episode_row(e: int, file_index: int, t0: float, n: int, starts: np.ndarray) -> dict:
    row = {"episode_index": e, "length": n, "data/chunk_index": 0, "data/file_index": file_index,
           "dataset_from_index": int(starts[e]), "dataset_to_index": int(starts[e]) + n}
    for key in CAMERAS:
        row.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": file_index,
                    f"videos/{key}/from_timestamp": t0, f"videos/{key}/to_timestamp": t0 + n / FPS})
    return row


def check_frames(frames: np.ndarray, globals_: list[int], camera: int = 0) -> None:
    """Frames are solid colours: mean abs error small, and the nearest palette colour is the right frame."""
    palette = np.stack([colour(g, camera) for g in range(sum(LENGTHS))]).astype(np.float32)
    means = frames.reshape(len(frames), -1, 3).mean(axis=1)
    nearest = np.abs(means[:, None] - palette[None]).sum(-1).argmin(1)
    assert nearest.tolist() == globals_
    err = np.abs(frames.astype(np.float32) - palette[globals_][:, None, None]).mean()
    assert err < 20, err


@pytest.fixture(scope="module")
def lerobot_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("lerobot") / "ds"
    write_lerobot(root)
    return root


def test_import_with_episode_index(lerobot_root: Path, tmp_path: Path) -> None:
    spec = LeRobotImport(lerobot_root, image_size=32, state_key="observation.state")
    stats = import_lerobot(spec, tmp_path / "out.safetensors")
    assert stats == {"episodes": 3, "frames": sum(LENGTHS), "camera": CAMERAS[0], "skipped": 0,
                     "state_key": "observation.state", "state_names": ["state_0", "state_1"], "actions": None}
    ds = open_dataset(tmp_path / "out.safetensors")
    assert ds.num_episodes == 3 and ds.frame_shape == (32, 32, 3)
    assert ds.meta.action_names == ("x", "y", "z") and ds.meta.fps == FPS
    start = 0
    for e, n in enumerate(LENGTHS):
        ep = ds.episode(e)
        assert ep.frames.shape == (n, 32, 32, 3)
        np.testing.assert_allclose(ep.actions, [action_of(e, t) for t in range(n - 1)])
        np.testing.assert_allclose(ep.state, [[t, -t] for t in range(n)])
        check_frames(ep.frames, list(range(start, start + n)))
        start += n


def test_import_other_camera_stride_and_max_episodes(lerobot_root: Path, tmp_path: Path) -> None:
    spec = LeRobotImport(lerobot_root, camera=CAMERAS[1], image_size=16, stride=2, max_episodes=2, state_key=None)
    stats = import_lerobot(spec, tmp_path / "out.safetensors")
    ds = open_dataset(tmp_path / "out.safetensors")
    assert stats["episodes"] == 2 and stats["camera"] == CAMERAS[1]
    assert ds.meta.frame_stride == 2 and ds.meta.fps == FPS / 2 and ds.state is None
    start = 0
    for e, n in enumerate(LENGTHS[:2]):
        kept = list(range(0, n, 2))
        ep = ds.episode(e)
        # the first action of each stride window, not the sum (LeRobot actions are mostly absolute)
        np.testing.assert_allclose(ep.actions, [action_of(e, t) for t in kept[:-1]])
        check_frames(ep.frames, [start + t for t in kept], camera=1)
        start += n


def test_import_without_episode_index_two_files(tmp_path: Path) -> None:
    """No meta/episodes: one video per data file, frames in row order."""
    root = tmp_path / "ds"
    write_lerobot(root, episodes_meta=False, files=((0, 1), (2,)))
    import_lerobot(LeRobotImport(root, image_size=16), tmp_path / "out.safetensors")
    ds = open_dataset(tmp_path / "out.safetensors")
    assert ds.episode_ends.tolist() == np.cumsum(LENGTHS).tolist()
    check_frames(ds.all_frames(), list(range(sum(LENGTHS))))


def test_cli_lerobot(lerobot_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli.safetensors"
    assert main(["data", "lerobot", str(lerobot_root), "--out", str(out), "--image-size", "16"]) == 0
    assert f"from camera {CAMERAS[0]}" in capsys.readouterr().out
    assert open_dataset(out).num_frames == sum(LENGTHS)


def test_missing_camera_lists_available_keys(lerobot_root: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="available video keys") as info:
        import_lerobot(LeRobotImport(lerobot_root, camera="observation.images.front"), tmp_path / "x.safetensors")
    assert all(k in str(info.value) for k in CAMERAS)


def test_missing_action_column_lists_columns(lerobot_root: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"'actions' not found; available columns: .*'action'"):
        import_lerobot(LeRobotImport(lerobot_root, action_key="actions"), tmp_path / "x.safetensors")


def test_missing_info_json(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"meta/info.json is missing"):
        import_lerobot(LeRobotImport(tmp_path), tmp_path / "x.safetensors")


def test_unreadable_video(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    write_lerobot(root)
    (root / "videos" / CAMERAS[0] / "chunk-000" / "file-000.mp4").write_bytes(b"not an mp4 at all" * 10)
    with pytest.raises(DatasetError, match="unreadable"):
        import_lerobot(LeRobotImport(root, image_size=16), tmp_path / "x.safetensors")
    assert not (tmp_path / "x.safetensors").exists()


def test_episode_index_beyond_the_video(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    write_lerobot(root)
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path).to_pylist()
    table[2][f"videos/{CAMERAS[0]}/from_timestamp"] += 5.0  # points past the end of the mp4
    pq.write_table(pa.Table.from_pylist(table), path)
    with pytest.raises(DatasetError, match=r"episode 2 frame 0 wants t = 6.900 s.*shorter than the data"):
        import_lerobot(LeRobotImport(root, image_size=16), tmp_path / "x.safetensors")


def test_the_action_bounds_come_from_meta_stats(lerobot_root: Path, tmp_path: Path) -> None:
    import_lerobot(LeRobotImport(root=lerobot_root, image_size=16), tmp_path / "out.safetensors")
    meta = open_dataset(tmp_path / "out.safetensors").meta
    assert (meta.action_low, meta.action_high) == (tuple(STATS_LOW), tuple(STATS_HIGH))


@pytest.mark.parametrize("stats", ['{"action": {"min": [0, 0], "max": [1, 1]}}', '{"action": {"min": "x"}}',
                                   '{"other": {}}'])
def test_unusable_stats_leave_the_bounds_unrecorded(lerobot_root: Path, tmp_path: Path, stats: str) -> None:
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(lerobot_root, root)
    (root / "meta" / "stats.json").write_text(stats)
    import_lerobot(LeRobotImport(root=root, image_size=16), tmp_path / "out.safetensors")
    assert open_dataset(tmp_path / "out.safetensors").meta.action_low is None


def test_corrupt_stats_json_is_named(lerobot_root: Path, tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(lerobot_root, root)
    (root / "meta" / "stats.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"stats\.json is not valid JSON"):
        import_lerobot(LeRobotImport(root=root, image_size=16), tmp_path / "out.safetensors")


def test_the_state_is_imported_by_default_with_its_names(tmp_path: Path) -> None:
    """lerobot/pusht names its state {"motors": [...]}: the names are kept, and the state is the robot's."""
    root = tmp_path / "ds"
    write_lerobot(root, state_names={"motors": ["pusher_x", "pusher_angle"]})
    stats = import_lerobot(LeRobotImport(root, image_size=16), tmp_path / "out.safetensors")
    ds = open_dataset(tmp_path / "out.safetensors")
    assert stats["state_key"] == "observation.state" and ds.state is not None
    assert ds.meta.info["state_names"] == ["pusher_x", "pusher_angle"] and ds.meta.info["state_view"] == "agent"
    from cape.state import state_feature_names

    assert state_feature_names(tuple(ds.meta.info["state_names"])) == (  # an angle is sin/cos-encoded by name
        "pusher_x", "sin(pusher_angle)", "cos(pusher_angle)")


def test_a_named_state_column_that_is_absent_is_an_error(lerobot_root: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"state column 'observation.joints' is not among.*--no-state"):
        import_lerobot(LeRobotImport(lerobot_root, state_key="observation.joints"), tmp_path / "x.safetensors")


def test_cli_actions_kind_and_no_state(lerobot_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "rel.safetensors"
    assert main(["data", "lerobot", str(lerobot_root), "--out", str(out), "--image-size", "16",
                 "--actions", "relative"]) == 0
    printed = capsys.readouterr()
    assert "state: observation.state ['state_0', 'state_1']" in printed.out and "--actions" not in printed.err
    assert open_dataset(out).meta.action_relative is True
    assert main(["data", "lerobot", str(lerobot_root), "--out", str(out), "--image-size", "16", "--no-state"]) == 0
    printed = capsys.readouterr()
    assert open_dataset(out).state is None and open_dataset(out).meta.action_relative is None
    assert "state: none" in printed.out and "pass --actions relative|absolute" in printed.err


def test_a_v21_dataset_names_its_layout_and_the_converter(tmp_path: Path) -> None:
    root = tmp_path / "v21"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1", "fps": FPS, "features": {
        CAMERAS[0]: {"dtype": "video", "shape": [3, H, W]}, "action": {"dtype": "float32", "shape": [3]}}}))
    path = root / "data" / "chunk-000" / "episode_000000.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(pa.table({"episode_index": [0, 0], "action": [[0.0] * 3, [1.0] * 3]}), path)
    with pytest.raises(DatasetError, match=r"LeRobot v2\.x dataset.*convert_dataset_v21_to_v30"):
        import_lerobot(LeRobotImport(root, image_size=16), tmp_path / "x.safetensors")


def test_the_pixel_only_recipe_runs_on_an_imported_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A LeRobot user's path: import (state = the robot's own), train with the frame decoder and the robot-state
    head, then fit-dynamics refuses that state and the model plans from pixels."""
    import torch

    from cape import load_checkpoint
    from cape.plan.cem import CEMConfig, goal_tokens, model_default_space, plan

    root, data, run = tmp_path / "ds", tmp_path / "imported.safetensors", tmp_path / "run"
    write_lerobot(root, state_names={"motors": ["pusher_x", "pusher_y"]})
    assert main(["data", "lerobot", str(root), "--out", str(data), "--image-size", "16", "--actions", "absolute"]) == 0
    assert main(["train", "--preset", "tiny", "--data", str(data), "--out", str(run), "--steps", "2", "--n-group", "2",
                 "--group-size", "4", "--recon-weight", "1", "--recon-size", "16", "--state-weight", "1",
                 "--no-pretrained", "--val-every", "2", "--ckpt-every", "2"]) == 0
    assert "is the robot's own" in capsys.readouterr().err
    model = load_checkpoint(run / "model.safetensors")
    assert model.config.state_features == ("pusher_x", "pusher_y") and model.config.recon_size == 16
    assert model.action_contract is not None and model.action_contract.relative is False
    assert main(["fit-dynamics", "--checkpoint", str(run / "model.safetensors"), "--data", str(data),
                 "--out", str(tmp_path / "dyn.safetensors"), "--steps", "1"]) != 0
    assert "robot's own" in capsys.readouterr().err and not (tmp_path / "dyn.safetensors").exists()
    assert model_default_space(model.config) == "latent"
    frames = torch.zeros(1, 16, 16, 3, dtype=torch.uint8)
    with torch.no_grad():
        goal = goal_tokens(model, model.context(frames + 50), "pixels")
        actions, _ = plan(model, model.context(frames), goal, CEMConfig(horizon=2, samples=8, elites=2, iterations=1,
                                                                       space="pixels"), seeds=[0])
    assert actions.shape == (1, 2, 3) and torch.isfinite(actions).all()
