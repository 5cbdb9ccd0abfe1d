"""The decimate stage: config, discovery, one model (process), worker isolation, Ray, the driver (stage).

May import mesh, formats and blender (in worker processes); never tokenize, toolkit or the CLI.
"""

