"""datasets.md and the README stay true to the code."""

import re
from pathlib import Path

import numpy as np

from meshgpt_data.format import FORMAT_NAME, FORMAT_VERSION, REJECTION_REASONS, SHARD_ARRAYS, SHARD_ATTRIBUTES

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


def test_every_array_documented_with_dtype_shape_and_meaning():
    rows = table_rows(DOC)
    for spec in SHARD_ARRAYS:
        assert rows[spec.name] == [spec.dtype, spec.shape, spec.meaning], spec.name


def test_documented_arrays_exist_in_code():
    section = DOC.split("### Shard arrays")[1].split("###")[0]
    documented = set(table_rows(section))
    assert documented == {s.name for s in SHARD_ARRAYS}


def test_attributes_and_reasons_documented():
    rows = table_rows(DOC)
    for key, meaning in SHARD_ATTRIBUTES.items():
        assert key in rows and rows[key][0].replace("`", "") == meaning.replace("`", ""), key
    for reason, meaning in REJECTION_REASONS.items():
        assert rows[reason][0].replace("`", "") == meaning, reason


def test_version_documented():
    assert f"## On-disk format, version {FORMAT_VERSION}" in DOC
    assert f'"{FORMAT_NAME}"' in DOC


def test_reading_snippet_runs(decimated, capsys):
    snippet = re.search(r"### Reading one mesh.*?```python\n(.*?)```", DOC, re.S).group(1)
    scope = {"DATASET": str(decimated)}
    exec(compile(snippet, "datasets.md", "exec"), scope)
    from meshgpt_data.dataset import DecimatedDataset

    model = DecimatedDataset(decimated)[scope["model_id"]]
    assert np.array_equal(scope["vertices"], model.selected.vertices)
    assert np.array_equal(scope["faces"], model.selected.faces)
    assert scope["model_id"] in capsys.readouterr().out


def test_readme_has_the_three_commands():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    install = re.search(r"<!-- install -->\n```bash\n(.*?)\n```", readme, re.S).group(1)
    test = re.search(r"<!-- test -->\n```bash\n(.*?)\n```", readme, re.S).group(1)
    assert re.search(r"<!-- main job -->\n```bash\n(.*?)\n```", readme, re.S)
    assert install in ci and test in ci
