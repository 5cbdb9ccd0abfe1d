"""Training: the torch data pipeline (data), the loop (loop), the autoencoder and GPT runs, plots.

May import nn and meshgpt_data's mesh, formats, toolkit.export (OBJ text); never evaluate, the CLI.
"""


