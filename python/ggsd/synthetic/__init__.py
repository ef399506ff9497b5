"""SYNTHETIC scenes, sensors, teacher and datasets (clearly synthetic: no real scan involved).

One place for every generator the demo, the tests and the benchmarks use:

* :mod:`ggsd.synthetic.mesh`: :class:`~ggsd.synthetic.mesh.SyntheticScene`, the mesh builder and
  surface samplers shared by the generators.
* :mod:`ggsd.synthetic.rooms`: indoor rooms — the random furnished room of the demo and the
  synthetic benchmark, the fixed-layout room of the superpoint tests, the plain box room of the
  geometry and fusion benchmarks (as a mesh) and of the network tests and benchmark (as a cloud).
* :mod:`ggsd.synthetic.lidar`: one spinning LiDAR, ray cast against a mesh.
* :mod:`ggsd.synthetic.streets`: outdoor streets swept by that LiDAR, the six-camera rig.
* :mod:`ggsd.synthetic.teacher`: rendered frames and the simulated 2D teacher, fused onto the
  points with :func:`ggsd.fusion.fuse`.
* :mod:`ggsd.synthetic.dataset`: the synthetic indoor and outdoor benchmarks in OpenScene's
  layout.

Importing this package imports none of them (the teacher needs the text encoders).
"""
