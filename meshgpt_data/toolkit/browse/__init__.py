"""``meshgpt-data browse``: a local web app (Flask + vendored three.js) that lists the models of a
decimated or tokenized dataset, or a folder of meshes, with filters and paging, and shows each
model's original / decimated / quantized meshes side by side in interactive 3D.

:mod:`.catalog` turns a source into one table of models and reads meshes on demand from the zarr
shards; :mod:`.app` is the web app. ``static/`` carries three.js (see ``static/VENDOR.md``), so the
viewer works offline. May import :mod:`meshgpt_data` modules; nothing else imports this package
except the CLI and :mod:`meshgpt_model.evaluate.study` (which reuses the viewer).
"""

from .app import create_app, serve
from .catalog import Catalog, decode_mesh, encode_mesh, open_source

__all__ = ["Catalog", "create_app", "decode_mesh", "encode_mesh", "open_source", "serve"]
