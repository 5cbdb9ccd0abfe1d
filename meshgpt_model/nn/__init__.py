"""The networks: face features, graph encoder, residual vertex quantizer, decoder, autoencoder, GPT.

torch modules only: imports nothing else of meshgpt_model and nothing of meshgpt_data.
"""

