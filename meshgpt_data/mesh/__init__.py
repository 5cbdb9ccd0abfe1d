"""Pure array functions on meshes: reading, geometry, quantize/order, adjacency, augment, Hausdorff,
structure (the checks that tell a generated mesh from a triangle soup).

The lowest layer: imports numpy, trimesh, scipy, pymeshlab (hausdorff), nothing else of ours.
"""

