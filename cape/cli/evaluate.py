"""`cape eval retrieval | actions | mpc | ranking | probe | episodes`: the paper's evaluations, a check of the
planning cost, and the export of `cape eval mpc`'s episodes for runners outside the package."""

from __future__ import annotations

import argparse
import importlib

EVALS = {"retrieval": "cape.eval.retrieval_cli", "actions": "cape.eval.actions", "mpc": "cape.eval.mpc",
         "ranking": "cape.eval.ranking_cli", "probe": "cape.eval.probe_cli",
         "episodes": "cape.eval.episodes_cli"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint")
    esub = p.add_subparsers(dest="eval_command", required=True, metavar="EVAL")
    for module in EVALS.values():
        importlib.import_module(module).register(esub)
