"""`cape bench serve`: /v1/plan latency and throughput against a real server, batching on and off.

Starts two `cape serve` subprocesses on loopback (the clients and the servers do not share a GIL): one with
batching (max_batch), one without (max_batch 1). For each client count (1, 4, 8 closed-loop clients) both
are measured back to back, so the slow drift of a shared CPU hits both alike.

The HTTP overhead is the end-to-end /plan time of one client minus the same plan run in-process (the current
image's encoding + `plan`, the goal token precomputed as the server's goal cache does), the two alternated
request by request. The per-request overhead (end-to-end minus the server's own encode + plan time) is
printed beside it: it is immune to the CPU's swings.

    cape bench serve --preset demo --samples 64 --iterations 5 --requests 5
"""

from __future__ import annotations

import base64
import contextlib
import io
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cape.atomic import write_json
from cape.bench.options import at_least, each_at_least, one_of
from cape.plan.cem import DEFAULTS

_CAPE = [sys.executable, "-c", "import sys; from cape.cli import main; sys.exit(main())"]
PRESETS = ("tiny", "demo")  # the presets whose random weights it may serve instead of a checkpoint file


@dataclass(frozen=True, kw_only=True)
class ServeBench:
    """`cape bench serve`'s options. These defaults are the command's (CEM's are `cape.plan.cem.DEFAULTS`).

    Not a `BenchOptions`: the servers pick their own device and seeds, and `threads` is a fixed count, the
    same for the servers (CAPE_THREADS) and the in-process baseline."""

    checkpoint: str | None = None  # None: the bundled demo checkpoint
    preset: str | None = None  # random weights of this preset instead of a checkpoint file
    samples: int = DEFAULTS.samples
    iterations: int = DEFAULTS.iterations
    elites: int = DEFAULTS.elites
    horizon: int = DEFAULTS.horizon  # clamped to the model's max horizon
    requests: int = 10  # requests per client
    clients: tuple[int, ...] = (1, 4, 8)  # concurrent closed-loop client counts, each measured
    max_batch: int = 8  # the server's max_batch with batching on
    max_wait_ms: float = 5.0
    threads: int | None = None  # torch threads, servers and in-process alike (None: torch's)
    image_size: int = 96
    json: Path | None = None  # also write the results to this JSON file

    def __post_init__(self) -> None:
        one_of(self, "preset", (None, *PRESETS))
        for name in ("iterations", "horizon", "requests", "max_batch", "image_size"):
            at_least(self, name, 1)
        at_least(self, "elites", 2)  # CEM refits a mean and a spread to its elites
        at_least(self, "samples", self.elites, "elites")
        at_least(self, "max_wait_ms", 0, whole=False)
        each_at_least(self, "clients", 1)
        if self.threads is not None:
            at_least(self, "threads", 1)


def run(opts: ServeBench) -> int:
    """Measure both servers, print the table, write the JSON (`opts.json`); torch's threads are restored."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(opts.threads or previous)  # the in-process baseline gets the server's thread count
    try:
        report = _bench(opts)
    finally:
        torch.set_num_threads(previous)
    print(_table(report))
    write_json(opts.json, report)
    return 0


def _bench(opts: ServeBench) -> dict[str, Any]:
    """Both servers up at once, so every client count measures batching on and off back to back."""
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = _checkpoint(opts, Path(tmp))
        body, in_process = _in_process(checkpoint, _frames(opts.image_size), opts)
        with _server(checkpoint, opts.max_batch, opts) as on, _server(checkpoint, 1, opts) as off:
            urls = {"on": on, "off": off}
            overhead = _overhead(in_process, body, urls, max(5, opts.requests))
            rows = [_measure(urls[mode], body, mode, c, opts.requests)
                    for c in opts.clients for mode in urls]
    keys = ("checkpoint", "preset", "samples", "iterations", "elites", "horizon", "requests", "max_batch",
            "max_wait_ms", "threads")
    return {"rows": sorted(rows, key=lambda r: (r["batching"] == "off", r["clients"])), "overhead": overhead,
            "config": {k: getattr(opts, k) for k in keys}}


# --- inputs ----------------------------------------------------------------------------------------------


def _checkpoint(opts: ServeBench, tmp: Path) -> Path:
    """A checkpoint file for the server: the given one, the bundled PushT model, or random weights of a preset."""
    from cape import PUSHT_CHECKPOINT, CapeConfig, CapeModel, save_checkpoint

    if opts.preset:
        import torch

        torch.manual_seed(0)
        return save_checkpoint(CapeModel(CapeConfig.preset(opts.preset)), tmp / f"{opts.preset}.safetensors")
    path = Path(opts.checkpoint) if opts.checkpoint else PUSHT_CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist (fix: --checkpoint PATH, or --preset demo "
                                "for random weights)")
    return path


def _frames(size: int) -> tuple[np.ndarray, np.ndarray]:
    """A real PushT frame and a goal a few pushes later; random pixels when gym-pusht is not installed."""
    try:
        from cape_sims.pusht import PushTSim
    except ImportError:
        rng = np.random.default_rng(0)
        return tuple(rng.integers(0, 255, (2, size, size, 3), dtype=np.uint8))  # type: ignore[return-value]
    sim = PushTSim(image_size=size)
    sim.reset(np.random.default_rng(0))
    frame = sim.render()
    for _ in range(5):
        sim.step(np.array([20.0, 0.0]))
    return frame, sim.render()


def _png_b64(array: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _in_process(checkpoint: Path, images: tuple[np.ndarray, np.ndarray],
                opts: ServeBench) -> tuple[dict[str, Any], Callable[[int], float]]:
    """The /plan body, and a function running the same plan in this process (ms): encode both + CEM."""
    import torch

    from cape.checkpoint import load_checkpoint
    from cape.plan.cem import CEMConfig, goal_tokens, plan

    model = load_checkpoint(checkpoint)
    horizon = min(opts.horizon, model.config.horizon)
    # The request names its cost space (the default), so the in-process baseline does exactly the server's work.
    cfg = CEMConfig(horizon=horizon, samples=opts.samples, elites=opts.elites, iterations=opts.iterations)
    frame, goal = (torch.from_numpy(x)[None] for x in images)
    with torch.inference_mode():
        # The server caches the goal's encoding (an MPC loop repeats it), so the baseline precomputes it too.
        goal_token = goal_tokens(model, model.context(goal), cfg.space)

    @torch.inference_mode()
    def run(seed: int) -> float:
        t0 = time.perf_counter()
        plan(model, model.context(frame), goal_token, cfg, seeds=[seed])
        return 1000 * (time.perf_counter() - t0)

    body = {"image": _png_b64(images[0]), "goal": _png_b64(images[1]), "horizon": horizon,
            "samples": opts.samples, "iterations": opts.iterations, "elites": opts.elites, "space": cfg.space}
    return body, run


# --- the server ------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _server(checkpoint: Path, max_batch: int, opts: ServeBench) -> Iterator[str]:
    """`cape serve` in a subprocess on a free loopback port; yields its URL once /readyz is 200."""
    port = _free_port()
    env = {**os.environ, "CAPE_MAX_BATCH": str(max_batch), "CAPE_MAX_WAIT_MS": str(opts.max_wait_ms),
           "CAPE_ACCESS_LOG": "false", "CAPE_LOG_LEVEL": "warning", "CAPE_API_KEYS": "",
           "CAPE_QUEUE_SIZE": "1024", "CAPE_MAX_SAMPLES": str(max(opts.samples, 2)),
           "CAPE_MAX_ITERATIONS": str(opts.iterations)}
    if opts.threads:
        env["CAPE_THREADS"] = str(opts.threads)
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen([*_CAPE, "serve", "--host", "127.0.0.1", "--port", str(port), "--checkpoint",
                                 str(checkpoint)], env=env, stdout=log, stderr=log)
        try:
            url = f"http://127.0.0.1:{port}"
            _wait_ready(url, proc, log)
            yield url
        finally:
            proc.terminate()
            proc.wait(30)


def _wait_ready(url: str, proc: subprocess.Popen, log: Any, timeout: float = 180.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            log.seek(0)
            raise RuntimeError(f"cape serve exited with {proc.returncode}:\n{log.read().decode()[-2000:]}")
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        time.sleep(0.1)
    raise RuntimeError(f"cape serve at {url} was not ready after {timeout:.0f} s")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --- load and report -------------------------------------------------------------------------------------


def _overhead(in_process: Callable[[int], float], body: dict[str, Any], urls: dict[str, str],
              reps: int) -> dict[str, Any]:
    """One client: in-process plans alternated with the same plan over HTTP to each server."""
    import httpx

    local: list[float] = []
    e2e: dict[str, list[float]] = {m: [] for m in urls}
    extra: dict[str, list[float]] = {m: [] for m in urls}
    clients = {m: httpx.Client(base_url=u, timeout=300) for m, u in urls.items()}
    try:
        for rep in range(reps + 1):  # rep 0 warms both paths up and is dropped
            ms = in_process(rep)
            for mode, http in clients.items():
                total, timing = _post(http, body, rep)
                if rep:
                    e2e[mode].append(total)
                    extra[mode].append(total - timing["encode"] - timing["plan"])
            if rep:
                local.append(ms)
    finally:
        for http in clients.values():
            http.close()
    med = float(np.median(local))
    return {"in_process_ms": med, **{m: {"e2e_p50_ms": float(np.median(e2e[m])),
                                         "overhead_ms": float(np.median(e2e[m])) - med,
                                         "per_request_overhead_ms": float(np.median(extra[m]))} for m in urls}}


def _measure(url: str, body: dict[str, Any], mode: str, clients: int, requests: int) -> dict[str, Any]:
    """`clients` closed-loop clients, `requests` each, all started together; latencies in ms."""
    import httpx

    results: list[list[tuple[float, dict[str, float]]]] = [[] for _ in range(clients)]
    start = threading.Barrier(clients + 1)

    def client(i: int) -> None:
        with httpx.Client(base_url=url, timeout=300) as http:
            _post(http, body, 0)  # connect before the clock starts
            start.wait()
            results[i] = [_post(http, body, 1000 * i + r) for r in range(requests)]

    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    lat = np.array([e2e for rs in results for e2e, _ in rs])
    batch = np.array([timing["batch_size"] for rs in results for _, timing in rs])
    return {"batching": mode, "clients": clients, "requests": int(lat.size), "p50_ms": float(np.median(lat)),
            "p99_ms": float(np.percentile(lat, 99)), "plans_per_s": lat.size / wall,
            "mean_batch": float(batch.mean())}


def _post(http: Any, body: dict[str, Any], seed: int) -> tuple[float, dict[str, float]]:
    """One /plan: (end-to-end ms, the server's timing_ms plus the batch size it ran in)."""
    t0 = time.perf_counter()
    r = http.post("/v1/plan", json={**body, "seed": seed})
    e2e = 1000 * (time.perf_counter() - t0)
    r.raise_for_status()
    answer = r.json()
    return e2e, {**answer["timing_ms"], "batch_size": answer["batch_size"]}


def _table(report: dict[str, Any]) -> str:
    lines = [f"{'batching':<9} {'clients':>7} {'requests':>8} {'p50 ms':>9} {'p99 ms':>9} {'plans/s':>8} "
             f"{'mean batch':>10}"]
    for r in report["rows"]:
        lines.append(f"{r['batching']:<9} {r['clients']:>7} {r['requests']:>8} {r['p50_ms']:>9.1f} "
                     f"{r['p99_ms']:>9.1f} {r['plans_per_s']:>8.2f} {r['mean_batch']:>10.2f}")
    o = report["overhead"]
    lines.append(f"in-process plan (encode image + CEM, goal cached), median: {o['in_process_ms']:.1f} ms")
    for mode in ("on", "off"):
        m = o[mode]
        lines.append(f"HTTP overhead, 1 client, batching {mode}: {m['overhead_ms']:.1f} ms (end-to-end p50 "
                     f"{m['e2e_p50_ms']:.1f} - in-process); per request (end-to-end - server encode+plan): "
                     f"{m['per_request_overhead_ms']:.1f} ms")
    return "\n".join(lines)
