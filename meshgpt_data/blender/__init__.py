"""Blender work: the dissolve sweep (dissolve), the preview grid (grid), 8-view FID renders (fid_views).

The only package that imports bpy (importing it loads bpy, before pymeshlab); may import mesh, formats.
"""

import bpy  # noqa: F401  (bpy first in any process that uses this package, before pymeshlab)
