"""docs/layout.md names every module, package and script of the repository, and nothing that is gone."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LISTED = ("meshgpt_data", "meshgpt_model", "bench", "pipelines")


def documented() -> set[str]:
    text = (ROOT / "docs" / "layout.md").read_text()
    return set(re.findall(r"^- `([^`]+)`:", text, flags=re.M))


def on_disk(root: Path = ROOT) -> set[str]:
    paths = set()
    for top in LISTED:
        for p in (root / top).rglob("*"):
            if "__pycache__" in p.parts or p.suffix not in (".py", ".sh"):
                continue
            rel = p.relative_to(root).as_posix()
            if p.name == "__init__.py":
                if p.parent.name != top:  # a subpackage: listed by its folder
                    paths.add(rel[: -len("__init__.py")])
                continue
            paths.add(rel)
    return paths


def test_every_module_and_script_is_listed_once():
    missing = sorted(on_disk() - documented())
    assert not missing, f"docs/layout.md lacks {missing}"


def test_every_listed_path_exists():
    gone = sorted(p for p in documented() if not (ROOT / p).exists())
    assert not gone, f"docs/layout.md lists paths that do not exist: {gone}"


def test_the_listing_sees_modules_packages_and_scripts(tmp_path):
    # a module, a subpackage (listed by its folder), a script; the top package's __init__ is not listed
    for rel in ("meshgpt_model/__init__.py", "meshgpt_model/nn/__init__.py", "meshgpt_model/nn/new.py",
                "bench/new.sh", "pipelines/notes.txt"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("")
    assert on_disk(tmp_path) == {"meshgpt_model/nn/", "meshgpt_model/nn/new.py", "bench/new.sh"}
    assert "meshgpt_model/nn/new.py" in on_disk(tmp_path) - documented()  # what the first test would report
