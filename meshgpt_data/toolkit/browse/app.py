"""The browse web app (Flask): the model list with filters and paging, a model page with the
original / decimated / quantized meshes side by side in three.js, the rejection list.

Routes: ``/`` (list; query: ``category``, ``split``, ``min_faces``, ``max_faces``, ``min_angle``,
``max_angle``, ``page``, ``per_page``), ``/model/<row>`` (query ``variant``), ``/mesh/<row>/<kind>.bin``
(query ``variant``; the :func:`~meshgpt_data.toolkit.browse.catalog.encode_mesh` wire format),
``/rejections``, ``/static/...`` (three.js vendored, no CDN). Every parameter is validated: a bad
one gives a 400 page naming it, an unknown model a 404, never a traceback.
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

from flask import Flask, Response, abort, render_template, request
from werkzeug.exceptions import HTTPException

from .catalog import MAX_PER_PAGE, Source, encode_mesh

HERE = Path(__file__).parent
STATIC = HERE / "static"


def _int_arg(name: str, default: int | None, lo: int | None = None, hi: int | None = None) -> int | None:
    text = request.args.get(name, "").strip()
    if not text:
        return default
    try:
        value = int(text)
    except ValueError:
        abort(400, f"{name} must be an integer, not {text[:40]!r}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        abort(400, f"{name} must be between {lo} and {hi}")
    return value


def _float_arg(name: str) -> float | None:
    text = request.args.get(name, "").strip()
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        abort(400, f"{name} must be a number, not {text[:40]!r}")
    if not math.isfinite(value):
        abort(400, f"{name} must be finite")
    return value


def install_error_pages(app: Flask) -> None:
    """Short plain pages for every error (no traceback, no host path)."""

    @app.errorhandler(HTTPException)
    def http_error(e: HTTPException):
        return render_template("error.html", code=e.code, name=e.name, message=e.description or ""), e.code

    @app.errorhandler(Exception)
    def server_error(e: Exception):  # noqa: ARG001
        app.logger.exception("request failed")
        return render_template("error.html", code=500, name="Internal Server Error", message="the server could not answer this request"), 500


def create_app(source: Source, title: str = "meshgpt browse") -> Flask:
    """The app for one opened source (:func:`~meshgpt_data.toolkit.browse.catalog.open_source`)."""
    app = Flask(__name__, static_folder=str(STATIC), template_folder=str(HERE / "templates"))
    app.config["MAX_CONTENT_LENGTH"] = 1 << 16
    catalog = source.catalog
    install_error_pages(app)
    # a model page and its mesh requests ask for the same meshes: read them once
    meshes = lru_cache(maxsize=16)(source.meshes)

    def model_row(row: int) -> int:
        if not 0 <= row < len(catalog):
            abort(404, f"no model at row {row}")
        return row

    def variant_arg(row: int) -> int:
        return _int_arg("variant", 0, 0, int(catalog.variants[row]) - 1)

    @app.get("/")
    def index():
        category = request.args.get("category", "").strip() or None
        split = request.args.get("split", "").strip() or None
        if category is not None and category not in catalog.category_names:
            abort(400, "unknown category")
        if split is not None and split not in catalog.split_names:
            abort(400, "unknown split")
        filters = dict(
            category=category,
            split=split,
            min_faces=_int_arg("min_faces", None, 0),
            max_faces=_int_arg("max_faces", None, 0),
            min_angle=_float_arg("min_angle"),
            max_angle=_float_arg("max_angle"),
        )
        per_page = _int_arg("per_page", 50, 1, MAX_PER_PAGE)
        rows = catalog.select(**filters)
        pages = max(1, -(-len(rows) // per_page))
        page = _int_arg("page", 1, 1, None)
        page = min(page, pages)
        shown = [catalog.row(i) for i in rows[(page - 1) * per_page : page * per_page]]
        query = {k: v for k, v in request.args.items() if k != "page" and v}
        return render_template(
            "list.html", title=title, kind=source.kind, total=len(catalog), matched=len(rows),
            models=shown, page=page, pages=pages, per_page=per_page, query=query,
            categories=catalog.category_names, splits=catalog.split_names,
            args=request.args, rejected=len(source.rejections), has_angles=source.has_variants,
        )

    @app.get("/model/<int:row>")
    def model(row: int):
        row = model_row(row)
        variant = variant_arg(row)
        views = meshes(row, variant)
        return render_template(
            "model.html", title=title, kind=source.kind, model=catalog.row(row), variant=variant,
            views=views, variants=source.variant_rows(row),
            rejections=source.model_rejections(row),
        )

    @app.get("/mesh/<int:row>/<kind>.bin")
    def mesh(row: int, kind: str):
        row = model_row(row)
        variant = variant_arg(row)
        for view in meshes(row, variant):
            if view.kind == kind:
                return Response(encode_mesh(view.vertices, view.faces), mimetype="application/octet-stream")
        abort(404, f"no {kind[:20]!r} mesh for this model")

    @app.get("/rejections")
    def rejections():
        per_page = 200
        items = source.rejections
        pages = max(1, -(-len(items) // per_page))
        page = min(_int_arg("page", 1, 1, None), pages)
        reasons: dict[str, int] = {}
        for r in items:
            reasons[r.get("reason", "?")] = reasons.get(r.get("reason", "?"), 0) + 1
        return render_template(
            "rejections.html", title=title, kind=source.kind, items=items[(page - 1) * per_page : page * per_page],
            total=len(items), reasons=sorted(reasons.items()), page=page, pages=pages,
        )

    @app.get("/favicon.ico")
    def favicon():
        return "", 204

    @app.after_request
    def headers(response: Response) -> Response:
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("Referrer-Policy", "no-referrer")
        return response

    return app


def serve(app: Flask, host: str = "127.0.0.1", port: int = 8765, announce=None) -> None:
    """Run ``app`` on werkzeug's threaded server until interrupted."""
    from werkzeug.serving import make_server

    server = make_server(host, port, app, threaded=True)
    if announce is not None:
        announce(f"http://{host}:{server.server_port}/")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
