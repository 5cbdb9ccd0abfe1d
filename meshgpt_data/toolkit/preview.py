"""``meshgpt-data preview``: original, decimated and quantized meshes of a dataset side by side."""

from __future__ import annotations

from pathlib import Path

from ..formats import spec as fmt


def preview(
    path: str | Path,
    out_png: str | Path,
    ids: list[str] | None = None,
    count: int = 6,
    cell_size: int = 256,
) -> Path:
    """A grid image: per model, the cleaned original beside the selected decimation beside its
    quantized form, rendered by Blender with edges drawn (see :mod:`meshgpt_data.blender.grid`).

    Works on decimated and tokenized datasets; the original is read again from the source tree
    recorded in the index (its cell stays empty, labelled, if the file is gone).
    """
    from ..blender.grid import render_grid
    from ..formats.decimated import DecimatedDataset
    from ..mesh.quantize import dequantize, quantize_mesh
    from ..mesh.reading import load_clean_mesh

    path = Path(path)
    index = fmt.read_index(path)
    if index["format"] == fmt.TOKENIZED_FORMAT_NAME:
        decimated_path = Path(index["source"])
        levels = int(index["config"]["levels"])
    else:
        decimated_path, levels = path, 128
    decimated = DecimatedDataset(decimated_path)
    source_root = Path(decimated.index["source_root"])
    up_axis = decimated.index["config"].get("up_axis", "y")
    if index["format"] == fmt.TOKENIZED_FORMAT_NAME:
        from ..formats.tokenized import TokenizedDataset

        held = TokenizedDataset(path)
        known = [i for i in decimated.ids if i in held]
    else:
        held, known = decimated, decimated.ids
    unknown = [i for i in ids or [] if i not in held]
    if unknown:
        example = f", e.g. {known[0]}" if known else ""
        raise ValueError(f"{path} holds no model {', '.join(unknown)} (it holds {len(known)} models{example}; "
                         "meshgpt-data browse lists them)")
    chosen = ids or known[:count]
    rows = []
    for model_id in chosen:
        model = decimated[model_id]
        try:
            v, f, _ = load_clean_mesh(source_root / model.source, up_axis=up_axis)
            original = (v, f, f"{model.id.split('/')[-1][:10]}: original {len(f)} faces")
        except Exception:
            original = None
        sel = model.selected
        q, qf = quantize_mesh(sel.vertices, sel.faces, levels)
        rows.append(
            [
                original,
                (sel.vertices, sel.faces, f"decimated {sel.angle:g}° {len(sel.faces)} faces"),
                (dequantize(q, levels), qf, f"{levels} levels {len(qf)} faces"),
            ]
        )
    render_grid(rows, out_png, cell_size=cell_size, titles=["original", "decimated", "quantized"])
    return Path(out_png)
