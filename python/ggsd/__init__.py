"""ggsd: open-vocabulary 3D semantic segmentation by Geometry Guided Self-Distillation.

Importing ``ggsd`` has no side effects and does not import PyTorch; the subpackages do what their
names say (``ggsd.geom`` geometry, ``ggsd.nn`` sparse networks, ``ggsd.data`` datasets, …).
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
