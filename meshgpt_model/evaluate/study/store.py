"""A preference study in one SQLite file: its pairs, participants and votes, and the report.

Layout (``SCHEMA``): ``meta`` (key -> JSON value: methods, questions, seed, the asset folder, the
cookie-signing secret), ``meshes`` (one row per mesh used, its method ``a``/``b`` or ``r`` for a reference shape, its file name
relative to the method's folder and an opaque ``asset`` name), ``pairs`` (the two meshes, which
one is on the left, the questions asked), ``participants`` and ``votes``. A vote row names the
participant, the pair, the question, the preferred method and the side it was shown on;
``UNIQUE(participant, pair, question)`` makes a second vote for the same thing impossible.

The database runs in WAL mode and every vote is committed before the server answers, so killing
the server loses nothing that was acknowledged. The meshes the participants see live in the
study's own folder (``<study>.files/`` beside the database), under random names that say
nothing about the method: ``<asset>.bin`` (the viewer's wire format) and, with renders,
``<asset>.png`` (the project's 8-view renders as one sheet).
"""

from __future__ import annotations

import json
import math
import secrets
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: The two questions of the paper's Table 2, by key.
QUESTIONS: dict[str, str] = {
    "shape": "Which shape is better?",
    "triangulation": "Which triangulation is better (closer to the triangle patterns of artist-made meshes)?",
}
SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS meshes (
    id INTEGER PRIMARY KEY, method TEXT NOT NULL CHECK (method IN ('a', 'b', 'r')), name TEXT NOT NULL,
    asset TEXT NOT NULL UNIQUE, faces INTEGER NOT NULL, vertices INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS pairs (
    id INTEGER PRIMARY KEY, a_mesh INTEGER NOT NULL REFERENCES meshes(id),
    b_mesh INTEGER NOT NULL REFERENCES meshes(id), a_left INTEGER NOT NULL, questions TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS participants (id TEXT PRIMARY KEY, created REAL NOT NULL, seed INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS votes (
    id INTEGER PRIMARY KEY, participant TEXT NOT NULL REFERENCES participants(id),
    pair INTEGER NOT NULL REFERENCES pairs(id), question TEXT NOT NULL,
    choice TEXT NOT NULL CHECK (choice IN ('a', 'b')), side TEXT NOT NULL CHECK (side IN ('left', 'right')),
    created REAL NOT NULL, UNIQUE (participant, pair, question));
"""
#: z-score of a two-sided 95 % interval.
Z95 = 1.959963984540054


class StudyError(ValueError):
    """A study cannot be created or opened (the message says why)."""


def connect(path: str | Path, create: bool = False) -> sqlite3.Connection:
    """A connection in WAL mode with a generous busy timeout (many server threads write)."""
    path = Path(path)
    if not create and not path.is_file():
        raise StudyError(f"{path} is not a study (no such file)")
    con = sqlite3.connect(str(path), timeout=30.0, isolation_level=None, check_same_thread=False)
    try:
        con.execute("PRAGMA journal_mode=WAL")
        con.execute("PRAGMA synchronous=FULL")  # a committed vote survives a power cut too
        con.execute("PRAGMA foreign_keys=ON")
        con.execute("PRAGMA busy_timeout=30000")
        if not create:
            tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            if not {"meta", "pairs", "votes"} <= tables:
                raise StudyError(f"{path} is not a study (no study tables)")
    except sqlite3.DatabaseError as e:
        con.close()
        raise StudyError(f"{path} is not a study: {e}") from e
    return con


def read_meta(con: sqlite3.Connection) -> dict:
    return {k: json.loads(v) for k, v in con.execute("SELECT key, value FROM meta")}


def assets_folder(study: str | Path) -> Path:
    study = Path(study)
    return study.with_name(study.name + ".files")


# ----------------------------------------------------------------------------- create


@dataclass
class _Mesh:
    method: str
    name: str
    vertices: np.ndarray  # (V, 3) float32, z up
    faces: np.ndarray  # (F, 3) int32


def _list_folder(folder: Path) -> list[tuple[str, Path]]:
    from meshgpt_data.mesh.reading import mesh_files

    if not folder.is_dir():
        raise StudyError(f"{folder} is not a folder")
    files = [(p.relative_to(folder).as_posix(), p) for p in mesh_files(folder)]
    if not files:
        raise StudyError(f"no mesh files (.obj, .ply, .off, .stl, .glb) under {folder}")
    return files


def _load(path: Path, permutation: list[int]) -> tuple[np.ndarray, np.ndarray]:
    from meshgpt_data.mesh.geometry import validate
    from meshgpt_data.mesh.reading import read_mesh

    v, f = read_mesh(path)
    validate(v, f)
    return v[:, permutation].astype(np.float32), f.astype(np.int32)


def create_study(
    a: str | Path,
    b: str | Path,
    out: str | Path,
    pairs: int | None = None,
    seed: int = 0,
    a_name: str | None = None,
    b_name: str | None = None,
    questions: str = "both",
    render: str = "viewer",
    render_size: int = 128,
    render_samples: int = 32,
    up_axis: str = "z",
    reference: str | Path | None = None,
    reference_count: int = 4,
) -> dict:
    """Write a study: ``pairs`` random (A mesh, B mesh) pairs from two sample folders.

    Parameters
    ----------
    a, b : folders of mesh files (searched recursively), e.g. two ``meshgpt-model sample`` outputs.
    out : the study's SQLite file (must not exist); the shown meshes go to ``<out>.files/``.
    pairs : number of pairs (default: as many as the smaller folder has meshes). Each folder's
        meshes are drawn without replacement while they last (then the draw starts over).
    seed : every random choice (which meshes, their pairing, left/right, pair order) follows it.
    questions : ``"both"`` (every pair asks both questions of Table 2) or ``"split"`` (half the
        pairs ask about shape, the other half about triangulation, as the paper's study did).
    render : ``"viewer"`` (participants turn the meshes in the 3D viewer), ``"cycles"`` or
        ``"workbench"`` (8 fixed views rendered by :mod:`meshgpt_data.blender.fid_views`, the project's
        renderer, shown as one sheet beside the 3D viewer).
    up_axis : the files' vertical axis.
    reference : a folder of real shapes (e.g. exported ground-truth meshes); ``reference_count``
        of them, drawn at random, are shown on the first page "to get an idea of the real
        distribution", as the paper's study did.

    Returns a summary (pairs, meshes, skipped files with reasons). Unreadable or invalid mesh
    files are skipped and listed with their reason; fewer than one usable mesh per side raises
    :class:`StudyError`.
    """
    from meshgpt_data.mesh.geometry import UP_AXIS_PERMUTATIONS
    from meshgpt_data.toolkit.browse.catalog import encode_mesh

    a, b, out = Path(a), Path(b), Path(out)
    if up_axis not in UP_AXIS_PERMUTATIONS:
        raise StudyError(f"up_axis must be one of x, y, z, not {up_axis!r}")
    if questions not in ("both", "split"):
        raise StudyError("questions must be 'both' or 'split'")
    if render not in ("viewer", "cycles", "workbench"):
        raise StudyError("render must be 'viewer', 'cycles' or 'workbench'")
    if out.exists():
        raise StudyError(f"{out} exists: a study is written once (choose another file)")
    if pairs is not None and pairs < 1:
        raise StudyError("pairs must be at least 1")
    if assets_folder(out).exists() and any(assets_folder(out).iterdir()):
        raise StudyError(f"{assets_folder(out)} exists and is not empty: remove it or choose another file")
    permutation = list(UP_AXIS_PERMUTATIONS[up_axis])
    rng = np.random.default_rng(seed)
    skipped: list[dict] = []
    loaded: dict[str, list[_Mesh]] = {}
    for method, folder in (("a", a), ("b", b)):
        files = _list_folder(folder)
        meshes = []
        for name, path in files:
            try:
                v, f = _load(path, permutation)
            except Exception as e:  # noqa: BLE001  (recorded with its reason, the study goes on)
                skipped.append({"method": method, "name": name, "reason": getattr(e, "reason", "unreadable"), "detail": str(getattr(e, "detail", e))})
                continue
            meshes.append(_Mesh(method, name, v, f))
        if not meshes:
            raise StudyError(f"no readable mesh under {folder} ({len(files)} files skipped)")
        loaded[method] = meshes
    n_pairs = pairs or min(len(loaded["a"]), len(loaded["b"]))
    loaded["r"] = []
    if reference is not None:
        # its own random stream: adding references leaves the pairs as they were
        files = _list_folder(Path(reference))
        for i in np.random.default_rng([seed, 2]).permutation(len(files)):
            if len(loaded["r"]) == reference_count:
                break
            try:
                loaded["r"].append(_Mesh("r", files[i][0], *_load(files[i][1], permutation)))
            except Exception as e:  # noqa: BLE001  (recorded, as for the methods' files)
                skipped.append({"method": "r", "name": files[i][0], "reason": getattr(e, "reason", "unreadable"), "detail": str(getattr(e, "detail", e))})

    def draw(count: int, n: int) -> np.ndarray:
        reps = -(-n // count)
        return np.concatenate([rng.permutation(count) for _ in range(reps)])[:n]

    a_pick, b_pick = draw(len(loaded["a"]), n_pairs), draw(len(loaded["b"]), n_pairs)
    a_left = rng.integers(0, 2, n_pairs).astype(bool)
    if questions == "split":
        asked = ["shape" if i < (n_pairs + 1) // 2 else "triangulation" for i in range(n_pairs)]
        asked = [asked[i] for i in rng.permutation(n_pairs)]
    else:
        asked = ["shape,triangulation"] * n_pairs
    order = rng.permutation(n_pairs)  # stored order: no hint of the draw order

    folder = assets_folder(out)
    folder.mkdir(parents=True, exist_ok=True)
    used: dict[tuple[str, int], int] = {}
    mesh_rows: list[tuple] = []
    for method, picks in (("a", a_pick), ("b", b_pick), ("r", np.arange(len(loaded["r"])))):
        for k in sorted(set(int(p) for p in picks)):
            used[(method, k)] = len(mesh_rows) + 1
            mesh_rows.append((method, k))
    # asset names are random (not from the seed, which a participant might guess): they reveal
    # neither the method nor the file name
    tokens = [secrets.token_hex(8) for _ in mesh_rows]
    con = connect(out, create=True)
    try:
        con.executescript(SCHEMA)
        con.execute("BEGIN")
        meta = {
            "version": 1,
            "created": time.time(),
            "methods": {"a": a_name or a.name, "b": b_name or b.name},
            "questions": QUESTIONS,
            "question_mode": questions,
            "seed": seed,
            "render": render,
            "assets": folder.name,
            "secret": secrets.token_hex(32),
            "skipped": skipped,
        }
        con.executemany("INSERT INTO meta VALUES (?, ?)", [(k, json.dumps(v)) for k, v in meta.items()])
        for (method, k), token in zip(mesh_rows, tokens):
            m = loaded[method][k]
            (folder / f"{token}.bin").write_bytes(encode_mesh(m.vertices, m.faces))
            con.execute("INSERT INTO meshes VALUES (?, ?, ?, ?, ?, ?)", (used[(method, k)], method, m.name, token, len(m.faces), len(m.vertices)))
        for pair_id, i in enumerate(order, start=1):
            con.execute(
                "INSERT INTO pairs VALUES (?, ?, ?, ?, ?)",
                (pair_id, used[("a", int(a_pick[i]))], used[("b", int(b_pick[i]))], int(a_left[i]), asked[i]),
            )
        con.execute("COMMIT")
    except BaseException:
        con.close()
        for leftover in (out, out.with_name(out.name + "-wal"), out.with_name(out.name + "-shm")):
            leftover.unlink(missing_ok=True)
        raise
    con.close()
    if render != "viewer":
        _render_sheets(folder, [(tokens[j], loaded[m][k]) for j, (m, k) in enumerate(mesh_rows)], render, render_size, render_samples)
    return {"study": str(out), "pairs": n_pairs, "meshes": len(mesh_rows), "references": len(loaded["r"]), "skipped": skipped, "render": render}


def _render_sheets(folder: Path, items: list[tuple[str, _Mesh]], engine: str, size: int, samples: int) -> None:
    """The 8 views of every mesh (meshgpt_data.blender.fid_views, as ``meshgpt-model render``), tiled 4 x 2
    into ``<asset>.png``; the per-view PNGs stay in ``renders/``."""
    import meshgpt_data.blender.fid_views as views  # bpy first in this process
    from PIL import Image

    renders = folder / "renders"
    manifest = views.render_folder(
        [(token, m.vertices, m.faces) for token, m in items], renders, size=size, engine=engine, samples=samples, progress=False,
    )
    if manifest["counts"]["failed"]:
        raise StudyError(f"{manifest['counts']['failed']} meshes could not be rendered (see {renders / views.FAILURES_NAME})")
    for token, _ in items:
        images = [np.asarray(Image.open(renders / token / f"view_{i}.png").convert("RGB")) for i in range(views.VIEW_COUNT)]
        Image.fromarray(views.contact_sheet(images, columns=4)).save(folder / f"{token}.png")


# ----------------------------------------------------------------------------- report


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (``(nan, nan)`` when ``n == 0``)."""
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    return (max(0.0, centre - half), min(1.0, centre + half))


def study_report(path: str | Path) -> dict:
    """Preference for method A per question: ``votes``, ``a_votes``, ``share`` (of votes
    preferring A), its 95 % Wilson interval, and the participants who voted."""
    con = connect(path)
    try:
        meta = read_meta(con)
        per_question = {}
        for key in QUESTIONS:
            n, a_votes, people = con.execute(
                "SELECT COUNT(*), COALESCE(SUM(choice = 'a'), 0), COUNT(DISTINCT participant) FROM votes WHERE question = ?", (key,)
            ).fetchone()
            lo, hi = wilson_interval(int(a_votes), int(n))
            per_question[key] = {
                "votes": int(n), "a_votes": int(a_votes), "share": (a_votes / n) if n else None,
                "ci95": [lo, hi] if n else None, "participants": int(people),
            }
        total, people = con.execute("SELECT COUNT(*), COUNT(DISTINCT participant) FROM votes").fetchone()
        pairs = con.execute("SELECT COUNT(*) FROM pairs").fetchone()[0]
        finished = con.execute(
            """SELECT COUNT(*) FROM (SELECT participant, COUNT(DISTINCT pair) AS n FROM votes GROUP BY participant)
               WHERE n = ?""", (pairs,)).fetchone()[0]
    finally:
        con.close()
    return {
        "study": Path(path).name, "methods": meta["methods"], "pairs": int(pairs), "votes": int(total),
        "participants": int(people), "finished_participants": int(finished), "questions": per_question,
    }


def report_table(reports: list[dict]) -> str:
    """Markdown in the layout of the paper's Table 2: a column per compared method (B), a row
    per question, the share of votes preferring A with its 95 % interval."""
    header = "| Preference | " + " | ".join(f"vs {r['methods']['b']}" for r in reports) + " |"
    lines = [header, "|---" + "|---:" * len(reports) + "|"]
    names = {r["methods"]["a"] for r in reports}
    a = names.pop() if len(names) == 1 else "A"
    for key, label in (("shape", "Shape"), ("triangulation", "Triangulation")):
        cells = []
        for r in reports:
            q = r["questions"][key]
            if not q["votes"]:
                cells.append("no votes")
            else:
                cells.append(f"{100 * q['share']:.2f}% [{100 * q['ci95'][0]:.1f}, {100 * q['ci95'][1]:.1f}] ({q['votes']} votes)")
        lines.append(f"| {a} {label} | " + " | ".join(cells) + " |")
    lines.append("| participants | " + " | ".join(str(r["participants"]) for r in reports) + " |")
    return "\n".join(lines)
