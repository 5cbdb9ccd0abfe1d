"""Pure array functions on meshes: reading, geometry, quantize/order, adjacency, augment, Hausdorff.

The lowest layer: imports numpy, trimesh, scipy, pymeshlab (hausdorff), nothing else of ours.
"""

