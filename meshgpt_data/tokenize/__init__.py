"""The tokenize stage (stage): a decimated dataset to quantized, canonically ordered, split meshes.

May import mesh and formats; never decimate, blender, toolkit or the CLI.
"""

