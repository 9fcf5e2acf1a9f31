"""Not written yet."""

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    sub.add_parser("plan", help="(not written yet)")
