"""Two-stage GGSD training: datasets and batches, augmentations, EMA, checkpoints, DDP, the loop.

Entry point: :func:`ggsd.train.engine.train` (``ggsd train`` on the command line).
"""
