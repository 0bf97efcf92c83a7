"""`xmodal-synth`: a synthetic town in the exact KITTI odometry layout.

``generate(out_root, seq, frames, seed, trajectory, overwrite, progress)`` writes a sequence,
``generate_towns(out_root, towns, workers)`` several, whole towns in parallel;
``build_world(...)`` gives the same world in memory (`SynthWorld.render(i)` returns the frame's
scan, image and per-pixel / per-point object ids). Modules: `scene` (meshes, town builder),
`sensors` (LiDAR, camera, materials, the embedded KITTI-00 rig), `routes`, `writer`.
"""

from .writer import SynthError, SynthWorld, build_world, generate, generate_towns

__all__ = ["SynthError", "SynthWorld", "build_world", "generate", "generate_towns"]
