"""`cape plan IMAGE GOAL`: plan actions from a camera frame and a goal image on disk, without a server.

    cape plan clients/examples/frame.png clients/examples/goal.png --steps 1 --seed 0
    cape plan clients/examples/frame.png clients/examples/goal.png --checkpoint runs/mine/model.safetensors \
        --low -20 -20 --high 20 20 --json p.json

The server's planner and CEM defaults (`cape.plan.cem.DEFAULTS`; an unset K is min(K, N)); the horizon
defaults to the model's. `--json` writes the fields of the server's /v1/plan
answer (actions, plan, cost, costs, timing_ms, seed, horizon).
"""

from __future__ import annotations

import argparse
import json
import secrets
from pathlib import Path

import torch
from cape_client.wire import PLANNER_NAMES, PlanResponse

from cape import PUSHT_CHECKPOINT
from cape.atomic import write_json
from cape.checkpoint import load_model
from cape.dtype import DEFAULT_DTYPE, DTYPE_REQUESTS, DtypeChoice, choose_dtype
from cape.errors import CapeInputError
from cape.images import read_frame
from cape.model import CapeModel
from cape.plan.cem import (
    COST_MODES,
    COST_SPACES,
    DEFAULTS,
    Bounds,
    CEMConfig,
    PlanInfo,
    default_elites,
    model_default_space,
    plan_images,
)
from cape.plan.inverse import model_default_planner, plan_inverse_images
from cape.threads import DEFAULT_THREADS, threads_arg


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="plan actions from a camera frame and a goal image (no server)")
    p.add_argument("image", type=Path, help="the current camera frame (PNG, JPEG, ...)")
    p.add_argument("goal", type=Path, help="the goal image")
    p.add_argument("--checkpoint", type=Path, default=PUSHT_CHECKPOINT, help="model (default: the bundled PushT model)")
    p.add_argument("--horizon", type=int, default=None, help="H: planned actions (default: the model's horizon)")
    p.add_argument("--samples", type=int, default=DEFAULTS.samples,
                   help=f"N candidates per CEM iteration (default {DEFAULTS.samples})")
    p.add_argument("--elites", type=int, default=None, help=f"K (default: min({DEFAULTS.elites}, N))")
    p.add_argument("--iterations", type=int, default=DEFAULTS.iterations, help=f"J (default {DEFAULTS.iterations})")
    p.add_argument("--steps", type=int, default=None, help="m: actions to execute (default: all H)")
    p.add_argument("--space", choices=list(COST_SPACES), default=None,
                   help="cost space (default: the model's, as the server: dynamics for a model with a dynamics "
                        "head, else latent)")
    p.add_argument("--planner", choices=PLANNER_NAMES, default=None,
                   help="cem, or inverse: the model's inverse dynamics head proposes the H actions, no search "
                        "(`cape fit-inverse`); default: the model's, as the server's")
    p.add_argument("--cost", choices=list(COST_MODES), default=DEFAULTS.cost,
                   help=f"cost mode: the final step or all (default: {DEFAULTS.cost})")
    p.add_argument("--low", type=float, nargs="+", default=None, help="lower action bound per dimension, raw units "
                   "(default: the range of the training actions, the checkpoint's action contract)")
    p.add_argument("--high", type=float, nargs="+", default=None, help="upper action bound per dimension")
    p.add_argument("--prefix", type=_prefix_arg, default=None, metavar="JSON",
                   help="raw actions the robot executes from IMAGE before the plan starts, as JSON rows, e.g. "
                        "'[[5, 0], [5, 0]]' (P x A; P + H within the model's horizon): the plan starts after them")
    p.add_argument("--seed", type=int, default=None, help="makes the plan reproducible (default: drawn, printed)")
    p.add_argument("--dtype", choices=DTYPE_REQUESTS, default=DEFAULT_DTYPE,
                   help="weights' dtype (default auto: bf16 on CUDA and on CPUs with native bf16 matmul, else fp32)")
    p.add_argument("--bf16", dest="dtype", action="store_const", const="bf16", default=DEFAULT_DTYPE,
                   help=argparse.SUPPRESS)  # older spelling of --dtype bf16
    p.add_argument("--device", default="cpu", help="cpu | cuda (default: cpu)")
    p.add_argument("--threads", type=threads_arg, default=DEFAULT_THREADS,
                   help="torch CPU threads: 'auto' (default: chosen per CEM iteration from measured speed, as the "
                        "server's CAPE_THREADS) or a fixed count (bit-exact replays of a --seed)")
    p.add_argument("--json", type=Path, default=None, help="also write the plan here")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    _check_options(args)  # everything the model is not needed for fails before it loads
    image, goal = read_frame(args.image), read_frame(args.goal)
    bounds = _bounds(args.low, args.high)
    dtype = choose_dtype(args.dtype, args.device)
    model = load_model(args.checkpoint, args.threads, dtype.dtype == "bf16").to(args.device)
    horizon = args.horizon if args.horizon is not None else model.config.horizon
    cfg = CEMConfig(horizon=horizon, samples=args.samples, iterations=args.iterations, steps=args.steps,
                    elites=args.elites if args.elites is not None else default_elites(args.samples),
                    cost=args.cost, space=args.space or model_default_space(model.config))
    seed = args.seed if args.seed is not None else secrets.randbits(63)
    prefix = None if args.prefix is None else _normalised_prefix(model, args.prefix).to(args.device)
    frames = image[None].to(args.device), goal[None].to(args.device)
    args.planner = args.planner or model_default_planner(model.config)
    if args.planner == "inverse":
        actions, info = _propose(model, *frames, cfg, bounds, prefix)
    else:
        actions, info = plan_images(model, *frames, cfg, bounds=bounds, seeds=[seed], prefix=prefix)
    result = _result(actions[0].tolist(), info, seed, cfg.horizon)
    _print(args, cfg, result, model.config.action_names, dtype)
    if args.json is not None:
        _write(args.json, result)
    return 0


def _propose(model: CapeModel, image: torch.Tensor, goal: torch.Tensor, cfg: CEMConfig, bounds: Bounds | None,
             prefix: torch.Tensor | None) -> tuple[torch.Tensor, PlanInfo]:
    """The inverse planner's answer, shaped as `plan_images`'s: the first m of its H actions."""
    if prefix is not None:
        raise CapeInputError("--planner inverse proposes from IMAGE only and takes no --prefix (fix: plan from the "
                             "frame after the prefix, or --planner cem)", "prefix")
    actions, info = plan_inverse_images(model, image, goal, cfg.horizon, bounds=bounds)
    return actions[:, :cfg.steps or cfg.horizon], info


def _prefix_arg(text: str) -> torch.Tensor:
    """--prefix JSON rows -> (P, A) float32, refused at parse time when it is not a non-empty list of rows."""
    try:
        rows = json.loads(text)
        prefix = torch.tensor(rows, dtype=torch.float32)
    except (ValueError, TypeError, RuntimeError) as exc:
        raise argparse.ArgumentTypeError(f"not JSON rows of numbers such as '[[5, 0], [5, 0]]' ({exc})") from exc
    if prefix.dim() != 2 or 0 in prefix.shape:
        raise argparse.ArgumentTypeError(f"must be P x A rows, e.g. '[[5, 0]]'; got shape {list(prefix.shape)}")
    return prefix


def _normalised_prefix(model: CapeModel, raw: torch.Tensor) -> torch.Tensor:
    """(P, A) raw -> (1, P, A) normalised, its width checked against the model's actions."""
    if raw.shape[1] != model.config.action_dim:
        raise CapeInputError(f"--prefix rows have {raw.shape[1]} numbers, the model's actions "
                             f"{model.config.action_dim} ({', '.join(model.config.action_names)})", "prefix")
    return model.normalize_actions(raw)[None]


def _check_options(args: argparse.Namespace) -> None:
    if args.seed is not None and not 0 <= args.seed < 2**63:
        raise CapeInputError(f"--seed {args.seed}: must be in [0, 2**63), as the server's", "seed")
    _check_device(args.device)
    if args.json is not None:
        _check_output(args.json)


def _check_output(path: Path) -> None:
    """Before the plan is made, so a mistyped --json path costs no planning time."""
    if path.is_dir() or path.name in ("", ".", ".."):
        raise CapeInputError(f"--json {path}: is a folder; give a file path such as plan.json", "json")
    folder = next((p for p in path.parents if p.exists()), None)
    if folder is not None and not folder.is_dir():
        raise CapeInputError(f"--json {path}: {folder} is a file, not a folder", "json")


def _check_device(device: str) -> None:
    try:
        kind = torch.device(device).type
    except RuntimeError as exc:
        raise CapeInputError(f"--device {device!r}: not a torch device (use cpu or cuda)", "device") from exc
    if kind == "cuda" and not torch.cuda.is_available():
        raise CapeInputError(f"--device {device}: this torch has no usable CUDA device; use --device cpu", "device")
    if kind not in ("cpu", "cuda"):
        raise CapeInputError(f"--device {device}: only cpu and cuda are supported", "device")


def _bounds(low: list[float] | None, high: list[float] | None) -> Bounds | None:
    if low is None and high is None:
        return None
    if low is None or high is None:
        raise CapeInputError("--low and --high go together: give both, one value per action dimension", "bounds")
    return Bounds(low, high)  # checks matching lengths, finiteness and low <= high; plan() checks the dims


def _result(actions: list[list[float]], info: PlanInfo, seed: int, horizon: int) -> PlanResponse:
    """The server's /v1/plan answer for one problem."""
    return PlanResponse(actions=actions, plan=info.plan[0].tolist(), cost=float(info.cost[0]),
                        costs=info.costs[0].tolist(), timing_ms=dict(info.timing_ms), seed=seed, horizon=horizon)


def _print(args: argparse.Namespace, cfg: CEMConfig, result: PlanResponse, names: tuple[str, ...],
           dtype: DtypeChoice) -> None:
    t = result.timing_ms
    search = (f"N = {cfg.samples}, K = {cfg.elites}, J = {cfg.iterations}, space {cfg.space}, seed {result.seed}"
              if args.planner == "cem" else "the inverse head's proposal (no search)")
    print(f"{args.image} -> {args.goal} ({args.checkpoint.name}): H = {cfg.horizon}, {search}")
    print(f"dtype {dtype.dtype} ({dtype.reason})")
    print(f"cost {result.cost:.4f} (best candidate: {result.costs[0]:.4f} at iteration 1, "
          f"{result.costs[-1]:.4f} at {len(result.costs)}); encode {t['encode']:.1f} ms, plan {t['plan']:.1f} ms")
    print("step  " + "  ".join(f"{n:>9}" for n in names))
    executed = len(result.actions)
    for i, row in enumerate(result.plan, start=1):
        mark = "  <- execute" if i <= executed else ""
        print(f"{i:>4}  " + "  ".join(f"{v:9.3f}" for v in row) + mark)


def _write(path: Path, result: PlanResponse) -> None:
    try:  # write_json: atomic, and NaN as null; fields left unset (batch_size) are not written
        write_json(path, result.model_dump(exclude_unset=True))
    except OSError as exc:
        raise CapeInputError(f"--json {path}: cannot write it ({exc.strerror or exc})", "json") from exc
