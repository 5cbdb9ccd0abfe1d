"""The networks: face features, graph encoder, residual vertex quantizer, decoder, autoencoder;
the GPT (model, sequences, generation, caches, losses, the hierarchical layout); checkpoints.

torch modules only: of meshgpt_model they import only the presets, of meshgpt_data only the
format's constants (the face limit).
"""
