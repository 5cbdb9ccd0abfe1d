"""Tools over datasets: info, stats, verify, preview, export, sample trees, bench, the browse viewer.

May import every lower layer (mesh, formats, blender, the stages); only the CLI sits above it.
"""

