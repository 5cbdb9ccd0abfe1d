"""Training: the torch data pipeline (data), the run's settings (config), AdamW and the schedule
(optim), device, precision and DDP (device), checkpoints and the metrics log, the loop (loop),
the autoencoder and GPT runs, plots.

May import nn, presets and meshgpt_data's mesh, formats and console; never inference, evaluate or
the CLI.
"""
