"""datasets.md and the README stay true to the code."""

import re
from pathlib import Path

import numpy as np

from meshgpt_data.formats.spec import (
    FORMAT_NAME,
    FORMAT_VERSION,
    REJECTION_REASONS,
    SHARD_ARRAYS,
    SHARD_ATTRIBUTES,
    TOKENIZED_ARRAYS,
    TOKENIZED_ATTRIBUTES,
    TOKENIZED_FORMAT_NAME,
    TOKENIZED_FORMAT_VERSION,
)

ROOT = Path(__file__).parent.parent
DOC = (ROOT / "datasets.md").read_text()


def table_rows(text: str) -> dict[str, list[str]]:
    """First-column key (without backticks) -> the other cells, for every markdown table row."""
    rows = {}
    for line in text.splitlines():
        if line.startswith("| `"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            rows[cells[0].strip("`")] = cells[1:]
    return rows


def section(title: str) -> str:
    """The text under a heading, up to the next heading."""
    return re.split(r"\n#+ ", DOC.split(f"\n{title}\n", 1)[1], maxsplit=1)[0]


ARRAY_SECTIONS = [("### Shard arrays", SHARD_ARRAYS), ("### Tokenized shard arrays", TOKENIZED_ARRAYS)]
ATTRIBUTE_SECTIONS = [
    ("### Shard attributes (`zarr.json` of the shard group)", SHARD_ATTRIBUTES),
    ("### Tokenized shard attributes", TOKENIZED_ATTRIBUTES),
]


def test_every_array_documented_with_dtype_shape_and_meaning():
    for title, specs in ARRAY_SECTIONS:
        rows = table_rows(section(title))
        assert set(rows) == {s.name for s in specs}, title  # nothing missing, nothing extra
        for spec in specs:
            assert rows[spec.name] == [spec.dtype, spec.shape, spec.meaning], spec.name


def test_attributes_and_reasons_documented():
    for title, attributes in ATTRIBUTE_SECTIONS:
        rows = table_rows(section(title))
        assert set(rows) == set(attributes), title
        for key, meaning in attributes.items():
            assert rows[key][0].replace("`", "") == meaning.replace("`", ""), key
    rows = table_rows(DOC)
    for reason, meaning in REJECTION_REASONS.items():
        assert rows[reason][0].replace("`", "") == meaning, reason


def test_version_documented():
    assert f"## On-disk format, version {FORMAT_VERSION}" in DOC
    assert f"## Tokenized format, version {TOKENIZED_FORMAT_VERSION}" in DOC
    assert f'"{FORMAT_NAME}"' in DOC and f'"{TOKENIZED_FORMAT_NAME}"' in DOC


def test_reading_snippet_runs(decimated, capsys):
    snippet = re.search(r"### Reading one mesh.*?```python\n(.*?)```", DOC, re.S).group(1)
    scope = {"DATASET": str(decimated)}
    exec(compile(snippet, "datasets.md", "exec"), scope)
    from meshgpt_data.formats.decimated import DecimatedDataset

    model = DecimatedDataset(decimated)[scope["model_id"]]
    assert np.array_equal(scope["vertices"], model.selected.vertices)
    assert np.array_equal(scope["faces"], model.selected.faces)
    assert scope["model_id"] in capsys.readouterr().out


def test_tokenized_reading_snippet_runs(tokenized, capsys):
    snippet = re.search(r"### Reading one tokenized mesh.*?```python\n(.*?)```", DOC, re.S).group(1)
    scope = {"TOKENIZED": str(tokenized)}
    exec(compile(snippet, "datasets.md", "exec"), scope)
    from meshgpt_data.formats.tokenized import TokenizedDataset

    mesh = TokenizedDataset(tokenized)[scope["model_id"]]
    assert np.array_equal(scope["tokens"], mesh.vertices) and np.array_equal(scope["faces"], mesh.faces)
    assert np.array_equal(scope["adjacency"], mesh.adjacency) and scope["split"] == mesh.split
    assert scope["sequence"].shape == (9 * len(mesh.faces),)
    assert scope["model_id"] in capsys.readouterr().out


def test_readme_has_the_three_commands():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    install = re.search(r"<!-- install -->\n```bash\n(.*?)\n```", readme, re.S).group(1)
    test = re.search(r"<!-- test -->\n```bash\n(.*?)\n```", readme, re.S).group(1)
    assert re.search(r"<!-- main job -->\n```bash\n(.*?)\n```", readme, re.S)
    assert install in ci and test in ci
