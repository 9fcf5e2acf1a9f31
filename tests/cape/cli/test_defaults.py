"""Defaults the command line resolves after parsing: an unset --checkpoint is the bundled model of --env."""

from pathlib import Path

import pytest


@pytest.mark.parametrize(("argv", "model"), [
    (["eval", "mpc", "--env", "metaworld-reach"], "arm"),
    (["eval", "mpc", "--env", "metaworld-push"], "arm"),
    (["eval", "mpc", "--env", "pusht"], "pusht"),
    (["eval", "retrieval"], "pusht"),
])
def test_an_unset_checkpoint_is_the_bundled_model_of_the_env(argv, model):
    from cape import BUNDLED_MODELS
    from cape.cli import build_parser
    from cape.cli.common import default_checkpoint

    args = build_parser().parse_args(argv)
    default_checkpoint(args)
    assert args.checkpoint == BUNDLED_MODELS[model]
    mine = build_parser().parse_args([*argv, "--checkpoint", "mine.safetensors"])
    default_checkpoint(mine)
    assert mine.checkpoint == Path("mine.safetensors")
