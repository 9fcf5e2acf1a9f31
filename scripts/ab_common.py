"""What the lever A/B scripts (scripts/ab-*.py) share: their rows printed and, with --json, written."""

from __future__ import annotations

import argparse
import json
from typing import Any


def finish(args: argparse.Namespace, rows: list[dict[str, Any]]) -> None:
    """Print each row (floats to 4 places) and write {"options", "rows"} to args.json when it is set."""
    for r in rows:
        print({k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}, flush=True)
    if args.json:
        args.json.write_text(json.dumps({"options": vars(args) | {"json": str(args.json)}, "rows": rows}, indent=2))
