"""Exports that reproduce another tool's own inputs and labels, computed that tool's way.

- `overlapnet`: PRBonn/OverlapNet's ground-truth overlap and yaw, depth / normal / intensity
  images (``xmodal-export overlapnet --root``, data_spec.md §8.2);
- `liploc`: LIP-Loc's camera and range-image inputs (``xmodal-export liploc``, §8.4).

The store's own labels and the HDF5 copy are in `kitti_xmodal.store.export`.
"""
