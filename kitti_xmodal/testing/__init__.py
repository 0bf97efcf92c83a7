"""Test support for kitti-xmodal and for code built on it: small seeded KITTI-layout sequences and
plain NumPy oracles of the kernels.

- ``fixtures``: tiny sequences on disk (``write_sequence``, ``write_kitti360_drive``, ...) and
  ``assert_same_store``;
- ``numpy_reference``: the labels (range images, visibility, pairs) written without Numba;
- ``overlap_reference``: the LiDAR-to-LiDAR overlap and yaw from their definition;
- ``synth_shading_reference``: the synthetic camera's shading as whole-array NumPy passes.

The tests and the benchmarks import them from here; none is used by the toolkit itself.
"""
