"""Two-stage GGSD training: EMA, checkpoints, DDP, the step guard, the loop.

The samples and batches it trains on come from :mod:`ggsd.loader`.

Entry point: :func:`ggsd.train.engine.train` (``ggsd train`` on the command line).
"""
