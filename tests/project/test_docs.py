"""datasets.md and the README stay true to the code."""

import re
from pathlib import Path

import numpy as np
import pytest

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

ROOT = Path(__file__).resolve().parents[2]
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


def test_api_snippet_runs(tokenized):
    pytest.importorskip("torch")
    snippet = re.search(r"### Reading with the package.*?```python\n(.*?)```", DOC, re.S).group(1)
    assert len(snippet.strip().splitlines()) <= 11  # the API in ten lines (and an import)
    scope = {"TOKENIZED": str(tokenized)}
    exec(compile(snippet, "datasets.md", "exec"), scope)
    assert scope["batch"]["faces"].shape[0] == min(8, len(scope["data"]))
    assert str(scope["peer_item"]["vertices"].dtype) == "torch.float32"
    assert scope["mesh"].split == "train"


def test_readme_has_the_three_commands():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    install = re.search(r"<!-- install -->\n```bash\n(.*?)\n```", readme, re.S).group(1)
    test = re.search(r"<!-- test -->\n```bash\n(.*?)\n```", readme, re.S).group(1)
    assert re.search(r"<!-- main job -->\n```bash\n(.*?)\n```", readme, re.S)
    assert install in ci and test in ci


# -- every command in the README and docs/ is a command line that parses -----------------------------

import shlex  # noqa: E402
import typing  # noqa: E402

DOC_FILES = [ROOT / "README.md", ROOT / "datasets.md", *sorted((ROOT / "docs").glob("*.md"))]
#: How a command line starts, and which program it is.
PROGRAMS = {"meshgpt-data": "data", "meshgpt-model": "model", "meshgpt_data.cli": "data", "meshgpt_model.cli": "model"}


def _apps() -> dict:
    import typer

    from meshgpt_data.cli import app as data_app
    from meshgpt_model.cli import app as model_app

    return {"data": typer.main.get_command(data_app), "model": typer.main.get_command(model_app)}


def command_lines(text: str) -> list[str]:
    """The meshgpt-data / meshgpt-model command lines of a markdown text: every line of its code
    blocks (continuations joined) and every inline code span that starts one."""
    found = []
    for block in re.findall(r"```[a-z]*\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            found.append(line)
    prose = re.sub(r"```[a-z]*\n.*?```", "", text, flags=re.S)
    found += re.findall(r"`([^`\n]+)`", prose.replace("\n", " "))
    return [line for line in found if re.search(r"(^|[\s/])(meshgpt-data|meshgpt-model|-m meshgpt_(data|model)\.cli)\b", line)]


def check_command(line: str, apps: dict) -> list[str]:
    """Problems of one command line: an unknown subcommand, an option the command lacks, a value
    outside an option's choices. Placeholders (``...``, ``[--opt x]``, ``A|B``, CAPITALS) pass."""
    try:
        tokens = shlex.split(line, comments=True)
    except ValueError:
        tokens = line.split()
    tokens = [t.strip("[]") for t in tokens]
    start = next((i for i, t in enumerate(tokens) if Path(t).name in PROGRAMS), None)
    if start is None:
        return []
    cmd = apps[PROGRAMS[Path(tokens[start]).name]]
    rest = tokens[start + 1:]
    path = []
    while rest and getattr(cmd, "commands", None) and not rest[0].startswith("-"):
        if rest[0] not in cmd.commands:
            if rest[0] in ("...", "|") or rest[0].isupper():
                return []
            return [f"{line!r}: no subcommand {rest[0]!r} under {' '.join(path) or 'the program'}"]
        path.append(rest[0])
        cmd = cmd.commands[rest.pop(0)]
    options = {opt: p for p in cmd.params for opt in [*p.opts, *p.secondary_opts]}
    problems = []
    for i, token in enumerate(rest):
        if token in ("|", "&&", ";", ">", "2>"):
            break  # the command ends there
        if not token.startswith("--") or token == "--":
            continue
        name, _, value = token.partition("=")
        if name == "--help":
            continue
        if name not in options:
            problems.append(f"{line!r}: {' '.join(path)} has no option {name}")
            continue
        choices = _choices(options[name])
        value = value or (rest[i + 1] if i + 1 < len(rest) else "")
        placeholder = not value or value.startswith("-") or "|" in value or value.isupper() or "$" in value or "<" in value or value == "..."
        if choices and not placeholder and value not in choices:
            problems.append(f"{line!r}: {name} {value!r} is not one of {choices}")
    return problems


def _choices(param) -> tuple | None:
    annotation = param.type_descriptor.annotation
    for candidate in (annotation, *typing.get_args(annotation)):
        if typing.get_origin(candidate) is typing.Literal:
            return typing.get_args(candidate)
    return None


def test_every_command_in_the_readme_and_docs_parses():
    apps = _apps()
    problems, checked = [], 0
    for doc in DOC_FILES:
        for line in command_lines(doc.read_text()):
            checked += 1
            problems += [f"{doc.name}: {p}" for p in check_command(line, apps)]
    assert checked > 60  # the check sees the commands (README, docs/*.md)
    assert problems == []


def test_the_command_check_catches_mistakes():
    apps = _apps()
    assert check_command("meshgpt-model train autoencoder --data d --out o --max-steps 5", apps) == []
    assert check_command("meshgpt-model sample runs/gpt --out s [--beam 0]  # comment --nope", apps) == []
    assert check_command("torchrun --nproc_per_node 8 -m meshgpt_model.cli train gpt --grad-accum 1", apps) == []
    assert check_command("meshgpt-model train autoencoder --steps 5", apps)  # no such option
    assert check_command("meshgpt-model traine autoencoder", apps)  # no such subcommand
    assert check_command("meshgpt-model train autoencoder --preset huge", apps)  # not a choice
    assert check_command("meshgpt-data export d --out o --format stl", apps)


def next_steps() -> str:
    readme = (ROOT / "README.md").read_text()
    return readme.split("## Next steps", 1)[1].split("\n## ", 1)[0]


def test_the_next_steps_walk_uses_what_the_quickstart_and_the_walk_write(tmp_path):
    """Every path the walk reads is written by pipelines/quickstart.sh or by an earlier command of
    the walk, and the exported chair it completes is a model of the quickstart's sample tree."""
    from meshgpt_data.toolkit.sample import write_sample_tree

    walk = next_steps()
    quickstart = (ROOT / "pipelines" / "quickstart.sh").read_text()
    written = set(re.findall(r'"\$work/([\w.]+)', quickstart))
    assert {"shapenet", "decimated", "tokenized", "export", "stats.png", "preview.png"} <= written
    for path in re.findall(r"data/quickstart/([\w.]+)", walk):
        assert path in written, path
    produced = set()
    apps = _apps()
    for line in command_lines(walk):
        assert check_command(line, apps) == []
        tokens = shlex.split(line, comments=True)
        for flag, value in zip(tokens, tokens[1:]):
            if flag in ("--autoencoder", "--samples") or (flag in ("plot", "reconstruct", "sample", "complete") and not value.startswith("-")):
                assert value in produced or value.startswith("data/quickstart/"), (line, value)
            if flag == "--out":
                produced.add(value)
    assert {"runs/ae", "runs/gpt", "samples"} <= produced
    ids = write_sample_tree(tmp_path / "tree", count=3, seed=0)  # the quickstart's own call
    for synset, model in re.findall(r"data/quickstart/export/(\d{8})/(\w+)\.obj", walk):
        assert f"{synset}/{model}" in ids


#: Words of a development log, which a user cannot follow.
LOG_WORDS = [r"this session", r"that session", r"the afternoon", r"\bissue \d+", r"\(issue", r"layout move",
             r"that morning", r"was lent to", r"the session that"]


def log_words(path: Path) -> str | None:
    """The first development-log phrase in ``path`` with some context, or None."""
    text = path.read_text()
    for pattern in LOG_WORDS:
        found = re.search(pattern, text, re.I)
        if found:
            return f"{path.relative_to(ROOT)}: {text[max(0, found.start() - 60):found.end() + 60]!r}"
    return None


def test_no_development_log_words_where_a_user_reads():
    found = [hit for doc in DOC_FILES if (hit := log_words(doc))]
    assert not found, found


def test_every_docs_page_is_dated_with_its_commit_and_machine():
    for doc in sorted((ROOT / "docs").glob("*.md")):
        text = doc.read_text()
        assert re.search(r"20\d\d-\d\d-\d\d", text) and re.search(r"commit [0-9a-f]{7}", text), doc.name
        assert "Xeon" in text or "machine" in text, doc.name


def test_the_readme_is_a_guide():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) < 250  # measurements and design records live in docs/
    for heading in ("## Three commands", "## Next steps", "## Proof that it learns", "## Where to go for more"):
        assert heading in readme
    assert "docs/mini_benchmark.md" in readme.split("## Proof that it learns", 1)[1].split("\n## ", 1)[0]
    for link in re.findall(r"\]\(((?:docs/)?[\w./-]+\.md)\)", readme):
        assert (ROOT / link).is_file(), link
    for doc in (ROOT / "docs").glob("*.md"):
        for link in re.findall(r"\]\(([\w./-]+\.(?:md|png))\)", doc.read_text()):
            assert (doc.parent / link).is_file(), (doc.name, link)


#: Source a user or a newcomer reads: the packages, the benchmarks, the recipes, the tests (this
#: file, which spells the phrases out, aside), the CI script.
CODE_FILES = [p for top in ("meshgpt_data", "meshgpt_model", "bench", "pipelines", "tests") for p in sorted((ROOT / top).rglob("*"))
              if p.suffix in (".py", ".sh") and p != Path(__file__).resolve()] + [ROOT / ".ci" / "run", ROOT / "pyproject.toml"]


def test_no_issue_numbers_or_log_words_in_code_or_comments():
    found = [hit for path in CODE_FILES if (hit := log_words(path))]
    assert not found, found


def test_code_references_to_readme_sections_name_sections_it_has():
    headings = set(re.findall(r"^#+ (.+)$", (ROOT / "README.md").read_text(), flags=re.M))
    for path in CODE_FILES:
        for name in re.findall(r'README,? "([^"]+)"', path.read_text()):
            assert name in headings, f"{path.relative_to(ROOT)} points at README \"{name}\", which the README lacks"
