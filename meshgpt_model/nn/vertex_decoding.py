"""Decoding rules: from the decoder's per-corner logits to coordinate bins.

MeshGPT's tokens are per vertex (Sec. 3.1: features averaged per vertex before the residual
quantizer), but its decoder predicts the 9 coordinates of every face, so a vertex shared by
six faces is decoded six times and the six answers need not agree. Two rules:

- ``"corner"``: each corner is the argmax of its own logits (the paper's and the authors'
  decoding). A shared code tuple can land in two bins in two faces (a crack), and two tuples
  in one bin within a face (a face that repeats a vertex).
- ``"vertex"``: what follows from per-vertex tokens. Every corner that carries the same code
  tuple is one vertex: its log-probabilities are summed over all its occurrences and it
  decodes to one position. Within a face the three vertices take distinct positions where the
  logits allow it: vertices are placed most confident first (the margin of their best position
  over the next), and each takes its best position among the top ``candidates`` bins per axis
  that no vertex already placed in one of its faces holds. A tuple that a face repeats (the
  GPT named one vertex twice) is decoded from that corner's own logits, as a vertex of its own.

Both rules are pure functions of the logits and the codes: the same inputs give the same bins.
"""

from __future__ import annotations

import itertools

import numpy as np

RULES = ("corner", "vertex")
#: The rule ``sample`` and ``complete`` use unless told.
DEFAULT_RULE = "vertex"


def corner_bins(log_probs: np.ndarray) -> np.ndarray:
    """``(F, 3, 3, L)`` log-probabilities (or logits) -> ``(F, 9)`` int64: each corner's argmax."""
    lp = np.asarray(log_probs)
    return lp.argmax(-1).reshape(len(lp), 9).astype(np.int64)


def vertex_keys(codes: np.ndarray) -> np.ndarray:
    """``(F, 3, D)`` code tuples -> ``(F * 3,)`` int64 vertex ids (0..V-1, in order of first
    occurrence): equal tuples share an id, except a tuple repeated inside one face, whose later
    corners get ids of their own."""
    c = np.asarray(codes, dtype=np.int64)
    f = len(c)
    if f == 0:
        return np.zeros(0, np.int64)
    tag = np.zeros((f, 3), np.int64)
    for later in (1, 2):
        for earlier in range(later):
            same = (c[:, later] == c[:, earlier]).all(-1) & (tag[:, later] == 0)
            tag[same, later] = 1 + np.flatnonzero(same) * 3 + later  # unique per corner
    keys = np.concatenate([c.reshape(f * 3, -1), tag.reshape(f * 3, 1)], axis=1)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    # renumber by first occurrence so the ids (and the placement order's ties) follow the sequence
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[inverse.reshape(-1)]


def vertex_bins(codes: np.ndarray, log_probs: np.ndarray, candidates: int = 3) -> np.ndarray:
    """The ``"vertex"`` rule (module docstring).

    codes : ``(F, 3, D)`` int, each corner's code tuple.
    log_probs : ``(F, 3, 3, L)`` float, each corner's log-probabilities per axis.
    candidates : bins per axis a vertex may take (``candidates ** 3`` positions, best first).

    Returns ``(F, 9)`` int64 bins, ``(v0 xyz, v1 xyz, v2 xyz)`` per face.
    """
    lp = np.asarray(log_probs, dtype=np.float64)
    f = len(lp)
    if f == 0:
        return np.zeros((0, 9), np.int64)
    if lp.shape[1:3] != (3, 3):
        raise ValueError(f"log_probs must be (F, 3, 3, L), not {lp.shape}")
    if np.asarray(codes).shape[:2] != (f, 3):
        raise ValueError(f"codes must be (F, 3, D) with F = {f}, not {np.asarray(codes).shape}")
    levels = lp.shape[-1]
    k = max(1, min(candidates, levels))
    vid = vertex_keys(codes)  # (3F,)
    n = int(vid.max()) + 1
    summed = np.zeros((n, 3, levels))
    np.add.at(summed, vid, lp.reshape(f * 3, 3, levels))
    top = np.argsort(-summed, axis=-1, kind="stable")[..., :k]  # (V, 3, k) bins, best first
    top_scores = np.take_along_axis(summed, top, -1)  # (V, 3, k)
    combos = np.array(list(itertools.product(range(k), repeat=3)))  # (k^3, 3)
    scores = top_scores[:, 0, combos[:, 0]] + top_scores[:, 1, combos[:, 1]] + top_scores[:, 2, combos[:, 2]]
    ranked = np.argsort(-scores, axis=1, kind="stable")  # (V, k^3) combos, best first
    best = np.take_along_axis(scores, ranked[:, :2], 1)
    margin = best[:, 0] - best[:, 1] if best.shape[1] > 1 else np.zeros(n)
    faces = vid.reshape(f, 3)
    neighbours: list[set[int]] = [set() for _ in range(n)]
    for a, b, c in faces.tolist():
        neighbours[a].update((b, c))
        neighbours[b].update((a, c))
        neighbours[c].update((a, b))
    position = np.full((n, 3), -1, np.int64)
    for v in np.argsort(-margin, kind="stable"):
        taken = {tuple(position[u]) for u in neighbours[v] if position[u, 0] >= 0}
        choice = None
        for j in ranked[v]:
            p = tuple(int(top[v, axis, combos[j, axis]]) for axis in range(3))
            if p not in taken:
                choice = p
                break
        if choice is None:  # every candidate is held by a neighbour: the best one
            j = ranked[v, 0]
            choice = tuple(int(top[v, axis, combos[j, axis]]) for axis in range(3))
        position[v] = choice
    return position[faces].reshape(f, 9)


def decode_bins(rule: str, codes: np.ndarray, log_probs: np.ndarray) -> np.ndarray:
    """``(F, 9)`` bins of one mesh by ``rule`` (:data:`RULES`)."""
    if rule == "corner":
        return corner_bins(log_probs)
    if rule == "vertex":
        return vertex_bins(codes, log_probs)
    raise ValueError(f"unknown decoding rule {rule!r}; choose from {RULES}")
