"""The study web app (Flask): one pair per page, a vote per question, progress, a thank-you page.

Each browser gets a participant id (random, in a signed, HttpOnly, SameSite=Strict session
cookie) and its own random order of the pairs; the next page is always the first pair of that
order the participant has not voted on, so no participant sees a pair again once answered. The
vote form carries a per-participant CSRF token and the pair id; the server accepts a vote only
for the participant's current pair, with a valid choice for every question the pair asks, and
stores it in one transaction before answering (``UNIQUE(participant, pair, question)`` turns a
replay into a 409, never a second vote). Files are served only from the study's own folder, by
their opaque names; pages show no paths and no method names.
"""

from __future__ import annotations

import hmac
import re
import secrets
import sqlite3
import threading
import time
from pathlib import Path

import numpy as np
from flask import Flask, abort, redirect, render_template, request, send_from_directory, session, url_for

from meshgpt_data.toolkit.browse.app import STATIC, install_error_pages

from .store import QUESTIONS, assets_folder, connect, read_meta

HERE = Path(__file__).parent
_ASSET = re.compile(r"^[0-9a-f]{16}\.(bin|png)$")
SIDES = ("left", "right")


def create_study_app(study: str | Path, per_participant: int | None = None) -> Flask:
    """The app for one study file (see :mod:`.store`). ``per_participant``: pairs shown to each
    participant (default: all)."""
    study = Path(study)
    con = connect(study)
    meta = read_meta(con)
    pairs = {
        row[0]: {"id": row[0], "a_mesh": row[1], "b_mesh": row[2], "a_left": bool(row[3]), "questions": row[4].split(",")}
        for row in con.execute("SELECT id, a_mesh, b_mesh, a_left, questions FROM pairs ORDER BY id")
    }
    assets = {row[0]: row[1] for row in con.execute("SELECT id, asset FROM meshes")}
    references = [row[0] for row in con.execute("SELECT asset FROM meshes WHERE method = 'r' ORDER BY id")]
    con.close()
    if not pairs:
        raise ValueError(f"{study} holds no pairs")
    pair_ids = np.array(sorted(pairs), np.int64)
    shown = len(pair_ids) if per_participant is None else max(1, min(per_participant, len(pair_ids)))
    folder = assets_folder(study)
    allowed = set(assets.values())
    with_sheets = meta.get("render", "viewer") != "viewer"

    app = Flask(__name__, static_folder=str(STATIC), template_folder=str(HERE / "templates"))
    app.secret_key = meta["secret"]
    app.config.update(
        SESSION_COOKIE_HTTPONLY=True, SESSION_COOKIE_SAMESITE="Strict", MAX_CONTENT_LENGTH=1 << 14,
        PERMANENT_SESSION_LIFETIME=30 * 24 * 3600,
    )
    install_error_pages(app)

    # SQLite lets one writer in at a time; waiting on a lock here instead of in SQLite's busy
    # handler (which sleeps in growing steps) keeps the slowest votes fast under load
    write_lock = threading.Lock()

    def db() -> sqlite3.Connection:
        return connect(study)

    def order_of(seed: int) -> list[int]:
        return [int(p) for p in np.random.default_rng(seed).permutation(pair_ids)[:shown]]

    def participant(con: sqlite3.Connection, create: bool) -> tuple[str, int] | None:
        pid = session.get("pid")
        if isinstance(pid, str):
            row = con.execute("SELECT seed FROM participants WHERE id = ?", (pid,)).fetchone()
            if row is not None:
                return pid, int(row[0])
        if not create:
            return None
        pid, seed = secrets.token_urlsafe(16), secrets.randbits(62)
        con.execute("INSERT INTO participants VALUES (?, ?, ?)", (pid, time.time(), seed))
        session.clear()
        session.permanent = True
        session["pid"] = pid
        session["csrf"] = secrets.token_urlsafe(32)
        return pid, seed

    def progress(con: sqlite3.Connection, pid: str, seed: int) -> tuple[int | None, int]:
        """The participant's next pair (None when done) and how many pairs they answered."""
        voted = {r[0] for r in con.execute("SELECT DISTINCT pair FROM votes WHERE participant = ?", (pid,))}
        order = order_of(seed)
        done = sum(1 for p in order if p in voted)
        return next((p for p in order if p not in voted), None), done

    @app.get("/")
    def start():
        con = db()
        try:
            who = participant(con, create=True)
            nxt, done = progress(con, *who)
        finally:
            con.close()
        if nxt is None:
            return redirect(url_for("thanks"), 303)
        return render_template("start.html", total=shown, done=done, questions=QUESTIONS, references=references)

    @app.get("/pair")
    def pair_page():
        con = db()
        try:
            who = participant(con, create=False)
            if who is None:
                return redirect(url_for("start"), 303)
            nxt, done = progress(con, *who)
        finally:
            con.close()
        if nxt is None:
            return redirect(url_for("thanks"), 303)
        pair = pairs[nxt]
        left, right = (pair["a_mesh"], pair["b_mesh"]) if pair["a_left"] else (pair["b_mesh"], pair["a_mesh"])
        return render_template(
            "pair.html", pair_id=nxt, number=done + 1, total=shown, csrf=session["csrf"],
            questions=[(q, QUESTIONS[q]) for q in pair["questions"]],
            left=assets[left], right=assets[right], sheets=with_sheets,
        )

    @app.post("/vote")
    def vote():
        token = request.form.get("csrf", "")
        expected = session.get("csrf")
        if not isinstance(expected, str) or not hmac.compare_digest(token.encode(), expected.encode()):
            abort(403, "the form is stale or was not sent from this study's page: reload the page")
        text = request.form.get("pair", "")
        if not text.isdigit() or int(text) not in pairs:
            abort(404, "unknown pair")
        pair = pairs[int(text)]
        choices = {}
        for q in pair["questions"]:
            side = request.form.get(q, "")
            if side not in SIDES:
                abort(400, f"answer every question: {q!r} must be left or right")
            a_side = "left" if pair["a_left"] else "right"
            choices[q] = ("a" if side == a_side else "b", side)
        extra = set(request.form) - {"csrf", "pair", *pair["questions"]}
        if extra:
            abort(400, "unexpected form fields")
        con = db()
        try:
            with write_lock:
                con.execute("BEGIN IMMEDIATE")  # the current-pair check and the insert agree
                who = participant(con, create=False)
                if who is None:
                    con.execute("ROLLBACK")
                    abort(403, "no participant for this browser: start at the first page")
                nxt, _ = progress(con, *who)
                if nxt != pair["id"]:
                    con.execute("ROLLBACK")
                    abort(409, "this pair is not the one to answer now (already answered, or not yet shown)")
                now = time.time()
                try:
                    con.executemany(
                        "INSERT INTO votes (participant, pair, question, choice, side, created) VALUES (?, ?, ?, ?, ?, ?)",
                        [(who[0], pair["id"], q, c, s, now) for q, (c, s) in choices.items()],
                    )
                except sqlite3.IntegrityError:
                    con.execute("ROLLBACK")
                    abort(409, "this vote was already stored")
                con.execute("COMMIT")
        finally:
            con.close()
        return redirect(url_for("pair_page"), 303)

    @app.get("/thanks")
    def thanks():
        con = db()
        try:
            who = participant(con, create=False)
            done = progress(con, *who)[1] if who else 0
        finally:
            con.close()
        return render_template("thanks.html", done=done, total=shown)

    @app.get("/asset/<name>")
    def asset(name: str):
        # only the study's own files, by their opaque names: no path can reach anything else
        if not _ASSET.match(name) or name.rsplit(".", 1)[0] not in allowed:
            abort(404, "no such file")
        if name.endswith(".png") and not with_sheets:
            abort(404, "no such file")
        return send_from_directory(folder, name, max_age=3600)

    @app.get("/favicon.ico")
    def favicon():
        return "", 204

    @app.after_request
    def headers(response):
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("X-Frame-Options", "DENY")
        response.headers.setdefault("Referrer-Policy", "no-referrer")
        response.headers.setdefault("Cache-Control", "no-store" if response.mimetype == "text/html" else "private, max-age=3600")
        return response

    return app
