"""The dependency lock: complete for pyproject.toml, inside its ranges, and its check finds drift."""

import importlib.util
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("lock", ROOT / "constraints" / "lock.py")
lock = importlib.util.module_from_spec(spec)
spec.loader.exec_module(lock)


def project_requirements() -> list[Requirement]:
    """Every requirement of the core and of every extra, the self-referencing `all` excluded."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    lines = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():
        lines += [line for line in extra if not line.startswith("meshgpt[")]
    return [Requirement(line) for line in lines]


def test_every_dependency_is_pinned_inside_its_range():
    pins = lock.read_pins(lock.CPU)
    for req in project_requirements():
        name = lock.canonical(req.name)
        assert name in pins, f"{req.name} is in pyproject.toml but not in the lock"
        assert req.specifier.contains(Version(pins[name]), prereleases=True), (
            f"lock pins {name}=={pins[name]}, outside pyproject's {req}"
        )


def test_torch_is_pinned_for_cpu_only():
    """GPU users take lock.txt with their own torch: it must not pin torch; cpu.txt must."""
    assert "torch" not in lock.read_pins(lock.LOCK)
    assert lock.read_pins(lock.CPU)["torch"] == "2.13.0"
    # nothing in the lock comes from a CUDA build of torch
    assert not [name for name in lock.read_pins(lock.LOCK) if name.startswith("nvidia-")]


def test_differences_names_each_kind_of_drift():
    pins = {"numpy": "1.26.4", "torch": "2.13.0", "zarr": "3.1.5", "ray": "2.61.0"}
    have = {"numpy": "1.26.4", "torch": "2.13.0+cpu", "zarr": "3.2.0", "flask": "3.1.3",
            "pip": "23.2.1", "meshgpt": "0.1.0"}
    assert lock.differences(pins, have) == [
        "ray: locked at 2.61.0, not installed",
        "zarr: locked at 3.1.5, installed 3.2.0",
        "flask: installed 3.1.3, not in the lock",
    ]
    exact = {k: v for k, v in have.items() if k != "flask"} | {"zarr": "3.1.5", "ray": "2.61.0"}
    assert lock.differences(pins, exact) == []


def test_read_pins_follows_nested_files_and_rejects_ranges(tmp_path):
    (tmp_path / "inner.txt").write_text("# comment\nZarr_Py==1.0  # trailing\n")
    (tmp_path / "outer.txt").write_text("-c inner.txt\ntorch==2.13.0\n")
    assert lock.read_pins(tmp_path / "outer.txt") == {"zarr-py": "1.0", "torch": "2.13.0"}
    (tmp_path / "bad.txt").write_text("numpy>=1.26\n")
    with pytest.raises(ValueError, match="numpy>=1.26"):
        lock.read_pins(tmp_path / "bad.txt")
