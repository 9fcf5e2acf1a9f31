"""`cape eval retrieval | actions | mpc | ranking | probe | episodes`: the paper's evaluations, a check of the
planning cost, and the export of `cape eval mpc`'s episodes for runners outside the package."""

from __future__ import annotations

import argparse

from cape.cli.eval_actions import register as actions
from cape.cli.eval_episodes import register as episodes
from cape.cli.eval_mpc import register as mpc
from cape.cli.eval_probe import register as probe
from cape.cli.eval_ranking import register as ranking
from cape.cli.eval_retrieval import register as retrieval

EVALS = (retrieval, actions, mpc, ranking, probe, episodes)  # each adds its sub-command


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint")
    esub = p.add_subparsers(dest="eval_command", required=True, metavar="EVAL")
    for add in EVALS:
        add(esub)
