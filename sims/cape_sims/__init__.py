"""CAPE's simulator wrappers, torch-free: the one home of each simulator that both sides step.

`cape` (data, evaluation, training's hard negatives) and the runners outside it (clients/*/run.py, which have
only `cape_client` and a simulator) import the same wrapper, so a frame rendered for training is the frame a
runner renders. Each module imports its simulator only when a wrapper is built.

    from cape_sims.pusht import PushTSim          # gym-pusht at model-step granularity (extra: pusht)
    from cape_sims.metaworld import MetaWorldSim  # Meta-World v3 (extra: metaworld)
"""
