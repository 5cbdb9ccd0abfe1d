"""Using a trained GPT run: sampling and completing meshes, and decoding what it generates."""
