"""`cape eval probe`: ridge R² of the true state from the model's tokens, per feature (cape/eval/probe.py).

    cape eval probe --episodes 100 --seed 1            # generated episodes of --env (state from the simulator)
    cape eval probe --data held_out.safetensors        # any native dataset with a `state` column
"""

from __future__ import annotations

import argparse

from cape.atomic import write_json
from cape.checkpoint import load_model
from cape.cli.common import add_common_args, held_out
from cape.eval.probe import SITES, run_probe
from cape.eval.sources import EpisodeList
from cape.state import dataset_state_names

PROBE_STEPS = 40  # model steps per generated episode, as the training data


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("probe", help="linear probe: how well the true state can be read from the model's tokens")
    add_common_args(p, episodes=100)
    p.add_argument("--horizon", type=int, default=None, help="h of the predicted tokens (default: the model's H)")
    p.add_argument("--sites", nargs="+", choices=SITES, default=list(SITES), help="which tokens to probe")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.episodes < 2:
        raise ValueError(f"--episodes {args.episodes}: the probe needs >= 2 (half train, half test)")
    model = load_model(args.checkpoint, args.threads)
    if args.horizon is not None and not 1 <= args.horizon <= model.config.horizon:
        raise ValueError(f"--horizon {args.horizon}: must be in [1, {model.config.horizon}] (the model's H)")
    source, episodes = held_out(args, model, PROBE_STEPS)
    if isinstance(source, EpisodeList):
        names, generator = source.spec.state_names, source.spec.generator
    else:
        names, generator = _names(source), source.meta.info.get("generator")
    res = run_probe(model, source.episode, episodes, names, args.horizon, args.sites, generator)
    print(f"linear probe, R² on {res.test_episodes} test episodes (ridge fitted on {res.train_episodes}); "
          f"predicted = ẑ after the recorded {res.horizon} actions vs the true state then")
    print(res.table())
    write_json(args.json, {"checkpoint": str(args.checkpoint), "seed": args.seed, **res.summary()})
    return 0


def _names(source: object) -> tuple[str, ...]:
    if getattr(source, "state", None) is None:
        raise ValueError(f"{source.path}: no `state` column; the probe needs the true state")  # type: ignore[attr-defined]
    return dataset_state_names(source.meta.info, source.state.shape[1])  # type: ignore[attr-defined]
