"""meshgpt data preparation: ShapeNet-style mesh collections to sharded zarr training sets.

    from meshgpt_data import TokenizedDataset
    ds = TokenizedDataset("data/quickstart/tokenized", split="train")
    mesh = ds[0]                      # TokenizedMesh: vertices (V, 3) bins, faces (F, 3), adjacency
    "03001627/66e6..." in ds          # membership within the view's split

The names below load on first use (``import meshgpt_data`` stays light); reading needs numpy and
zarr only.
"""

from __future__ import annotations

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("meshgpt")
except PackageNotFoundError:  # a checkout that was not installed
    __version__ = "unknown"

#: public name -> the module that defines it
_EXPORTS = {
    "TokenizedDataset": "meshgpt_data.formats.tokenized",
    "TokenizedMesh": "meshgpt_data.formats.tokenized",
    "DecimatedDataset": "meshgpt_data.formats.decimated",
    "FormatError": "meshgpt_data.formats.spec",
    "dequantize": "meshgpt_data.mesh.quantize",
    "verify": "meshgpt_data.toolkit.verify",
    "export_dataset": "meshgpt_data.toolkit.export",
}
__all__ = ["__version__", *_EXPORTS]


def lazy_exports(package: str, exports: dict[str, str]):
    """``__getattr__`` and ``__dir__`` for a package whose public names load on first use:
    ``exports`` maps each name to the module that defines it."""

    def __getattr__(name: str):
        if name in exports:
            value = getattr(import_module(exports[name]), name)
            setattr(import_module(package), name, value)
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(["__version__", *exports])

    return __getattr__, __dir__


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
