"""A robot control loop on the CAPE service: camera frame -> plan -> send actions, with the latency budget.

Copy this file and replace the two fakes (`FakeCamera`, `FakeRobot`) with your camera and your robot's
command interface; everything else is what a real loop needs. Only `cape-client` is required
(pip install ./clients/python); `--camera pusht` renders real PushT frames instead and needs `cape[sim]`.

    cape serve &                                   # the bundled models (pusht, the default, and arm), http://127.0.0.1:8000
    python clients/examples/robot_loop.py --steps 20 --hz 5

Each step prints where the control period went: reading the camera, waiting for the plan (client round
trip; the server's own decode / queue / encode / CEM split beside it) and sending the action, and the slack
left in the period. A plan that does not fit the period is the first thing to fix: fewer samples or
iterations, a shorter horizon, replanning every few steps (`--replan-every`), or a GPU server.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from cape_client import CapeClient, CapeClientError, MPCController


class FakeCamera:
    """Stands in for a camera: a grey table with a blue disc (the robot) wherever FakeRobot put it."""

    def __init__(self, size: int = 96) -> None:
        self.size = size
        self.position = np.array([0.3, 0.6]) * size  # pixels

    def read(self) -> np.ndarray:
        return draw(self.size, self.position)


class FakeRobot:
    """Stands in for the robot: moves the camera's disc by the action (interpreted as dx, dy)."""

    def __init__(self, camera: FakeCamera, scale: float) -> None:
        self.camera, self.scale = camera, scale

    def send(self, action: np.ndarray) -> None:
        step = np.clip(np.asarray(action[:2], dtype=np.float64) * self.scale, -10, 10)
        self.camera.position = np.clip(self.camera.position + step, 0, self.camera.size - 1)


class PushTCamera:
    """Real PushT frames from gym-pusht (needs `cape[sim]`): the pusher moves by the actions sent."""

    def __init__(self, size: int = 96) -> None:
        from cape_sims.pusht import PushTSim  # lazy: only this option needs cape and the simulator

        self.sim = PushTSim(image_size=size)
        self.sim.reset(np.random.default_rng(0))

    def read(self) -> np.ndarray:
        return self.sim.render()

    def send(self, action: np.ndarray) -> None:
        self.sim.step(np.asarray(action, dtype=np.float64))

    def goal(self) -> np.ndarray:
        """The frame after a few scripted moves, then back to the start: a reachable goal."""
        start = self.sim.state()
        for _ in range(3):
            self.sim.step(np.array([30.0, -20.0]))
        frame = self.sim.render()
        self.sim.set_state(start)
        return frame


def draw(size: int, position: np.ndarray) -> np.ndarray:
    yy, xx = np.mgrid[:size, :size]
    frame = np.full((size, size, 3), 200, dtype=np.uint8)
    disc = (xx - position[0]) ** 2 + (yy - position[1]) ** 2 <= (size / 12) ** 2
    frame[disc] = (40, 80, 220)
    return frame


@dataclass
class Budget:
    """Per-step times in ms, to see where the control period goes."""

    period_ms: float
    rows: list[dict[str, float]] = field(default_factory=list)

    def add(self, row: dict[str, float]) -> dict[str, float]:
        row["slack"] = self.period_ms - row["camera"] - row["act"] - row["send"]
        self.rows.append(row)
        return row

    def summary(self) -> str:
        lines = [f"latency budget: {self.period_ms:.0f} ms per step; "
                 f"{sum(r['slack'] < 0 for r in self.rows)} of {len(self.rows)} steps over budget"]
        for k in ("camera", "act", "send", "server"):
            v = np.asarray([r.get(k, 0.0) for r in self.rows])
            lines.append(f"  {k:<7} p50 {np.median(v):8.1f} ms   p95 {np.percentile(v, 95):8.1f} ms")
        slack = np.asarray([r["slack"] for r in self.rows])
        lines.append(f"  slack   p50 {np.median(slack):8.1f} ms   worst {slack.min():6.1f} ms")
        plans = [r for r in self.rows if r["replanned"]]
        if plans:
            lines.append(f"  replanning steps: act p50 {np.median([r['act'] for r in plans]):.1f} ms "
                         f"({len(plans)} plans); queued steps cost almost nothing")
        return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="camera -> CAPE plan -> robot, with the latency budget")
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--api-key", default=None)
    p.add_argument("--steps", type=int, default=20, help="control steps to run")
    p.add_argument("--hz", type=float, default=5.0, help="control rate: the budget per step is 1000/hz ms")
    p.add_argument("--camera", choices=["synthetic", "pusht"], default="synthetic")
    p.add_argument("--replan-every", type=int, default=1, help="m: execute m planned actions per plan")
    p.add_argument("--horizon", type=int, default=None, help="H (default: the server's)")
    p.add_argument("--samples", type=int, default=None, help="CEM samples (default: the server's)")
    p.add_argument("--iterations", type=int, default=None, help="CEM iterations (default: the server's)")
    p.add_argument("--action-scale", type=float, default=96 / 512,
                   help="synthetic robot: pixels per action unit (PushT actions are px of a 512 px workspace)")
    p.add_argument("--no-sleep", action="store_true", help="do not wait out the rest of each period")
    p.add_argument("--overlap", action="store_true",
                   help="plan the next chunk in the background while the current one executes, with its rest as "
                        "the plan's prefix (MPCController(overlap=True)): the robot does not wait for plans")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    # Retries cover a server that restarts or is still loading; the timeout bounds how long one step may block.
    client = CapeClient(args.url, args.api_key, timeout=10.0, retries=3)
    info = client.info()
    print(f"server {args.url}: {info.model or info.encoder}, actions {info.action_names} "
          f"(dim {info.action_dim}), max horizon {info.horizon}")

    if args.camera == "pusht":
        camera = PushTCamera()
        robot, goal = camera, camera.goal()
    else:
        camera = FakeCamera()
        robot, goal = FakeRobot(camera, args.action_scale), draw(camera.size, np.array([0.7, 0.35]) * camera.size)

    # The controller holds the goal, queues the planned actions and replans every m steps, warm-starting
    # each plan from the previous one (the server keeps no state: the warm start travels in the request).
    options = {k: v for k, v in (("samples", args.samples), ("iterations", args.iterations)) if v is not None}
    controller = MPCController(client, goal, replan_every=args.replan_every, horizon=args.horizon,
                               overlap=args.overlap, **options)
    budget = Budget(1000.0 / args.hz)

    for step in range(args.steps):
        t0 = time.perf_counter()
        frame = camera.read()                                   # 1. camera frame
        t1 = time.perf_counter()
        try:
            action = controller.act(frame)                      # 2. plan (or the next queued action)
        except CapeClientError as exc:                          # a robot must have a safe fallback
            print(f"step {step}: planning failed ({exc}); holding still")
            action = np.zeros(info.action_dim, dtype=np.float32)
        t2 = time.perf_counter()
        robot.send(action)                                      # 3. send the action
        t3 = time.perf_counter()

        server = controller.last.timing_ms if controller.replanned and controller.last else {}
        row = budget.add({"camera": 1000 * (t1 - t0), "act": 1000 * (t2 - t1), "send": 1000 * (t3 - t2),
                          "server": server.get("total", 0.0), "replanned": float(controller.replanned)})
        split = " ".join(f"{k} {server[k]:.1f}" for k in ("decode", "queue", "encode", "plan") if k in server)
        print(f"step {step:3d}: action {np.array2string(action, precision=2)} | camera {row['camera']:5.1f} "
              f"act {row['act']:6.1f} send {row['send']:4.1f} ms | slack {row['slack']:7.1f} ms"
              + (f" | server {server.get('total', 0):.1f} ms ({split})" if server else " | queued"))
        if not args.no_sleep:
            time.sleep(max(0.0, row["slack"]) / 1000)           # hold the control rate

    print(budget.summary())
    controller.close()
    client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
