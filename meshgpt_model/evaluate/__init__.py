"""Evaluation: shape metrics (MMD/COV/1-NNA, novelty), FID/KID on 8-view renders, the user study.

May import train, nn and meshgpt_data's mesh, formats, blender renders, browse viewer; never the CLI.
"""

