"""When the shape metrics are computed from too few shapes to mean anything, and why.

The figures of ``evaluate generation`` are counts over small sets in disguise:

- COV is the share of the N_ref reference shapes that are some sample's nearest, so it moves in
  steps of 100 / N_ref points (one reference shape: 0 or 100 %);
- 1-NNA is the accuracy of a nearest-neighbour classifier over the N_gen + N_ref shapes, so it moves in
  steps of 100 / (N_gen + N_ref) points, and its ideal of 50 % holds only for sets of equal size
  (the paper samples as many shapes as the reference holds);
- MMD is a mean over the N_ref reference shapes of a minimum over the samples.

Below :data:`MIN_SHAPES` shapes in a set one shape moves COV or 1-NNA by more than 5 points, so
the commands warn. ``evaluate novelty``'s percentiles of the nearest distance over N samples
are the extremes themselves below 20 samples (the 5th and 95th percentile fall between the two
smallest and the two largest values), and a nearest training shape among a handful says little
about copying.
"""

from __future__ import annotations

#: Fewer shapes than this in a set and one shape moves COV or 1-NNA by more than 5 points.
MIN_SHAPES = 20

#: Sets whose sizes differ more than this factor: 1-NNA's 50 % ideal no longer holds.
MAX_SIZE_RATIO = 2.0


def set_size_warnings(generated: int, reference: int, where: str = "") -> list[str]:
    """Warnings for COV / MMD / 1-NNA over ``generated`` samples and ``reference`` shapes."""
    at = f" ({where})" if where else ""
    out = []
    if reference < MIN_SHAPES:
        out.append(f"only {reference} reference shape{'s' if reference != 1 else ''}{at}: COV moves in steps of "
                   f"{100 / max(reference, 1):.0f} points and MMD averages over {reference}; "
                   f"use a reference split of at least {MIN_SHAPES} shapes (the paper: hundreds)")
    if generated < MIN_SHAPES:
        out.append(f"only {generated} generated mesh{'es' if generated != 1 else ''}{at}: 1-NNA moves in steps of "
                   f"{100 / max(generated + reference, 1):.0f} points and few reference shapes can be covered; "
                   f"sample at least {MIN_SHAPES} (the paper: as many as the reference holds)")
    if generated and reference and max(generated, reference) / min(generated, reference) > MAX_SIZE_RATIO:
        out.append(f"{generated} generated against {reference} reference shapes{at}: 1-NNA's ideal of 50 % holds for "
                   f"sets of equal size only; sample as many meshes as the reference holds")
    return out


def generation_warnings(report) -> list[str]:
    """Warnings for a :class:`~meshgpt_model.evaluate.shape_metrics.GenerationReport`: the
    overall row's sets, then each category whose own sets are too small."""
    out = set_size_warnings(int(report.overall["generated"]), int(report.overall["reference"]))
    for name, row in sorted(report.categories.items()):
        if row["generated"] < MIN_SHAPES or row["reference"] < MIN_SHAPES:
            if int(row["generated"]) != int(report.overall["generated"]) or int(row["reference"]) != int(report.overall["reference"]):
                out.append(f"category {name}: {row['generated']} generated, {row['reference']} reference shapes; "
                           f"its row is as rough as that")
    return out


def novelty_warnings(samples: int, train: int | None, k: int = 3) -> list[str]:
    """Warnings for ``evaluate novelty`` over ``samples`` against ``train`` training shapes."""
    out = []
    if samples < MIN_SHAPES:
        out.append(f"only {samples} sample{'s' if samples != 1 else ''}: the 5th and 95th percentiles of the nearest "
                   f"distance are the extremes themselves; evaluate at least {MIN_SHAPES}")
    if train is not None and train < MIN_SHAPES:
        out.append(f"only {train} training shape{'s' if train != 1 else ''} to search"
                   + (f" (fewer than k = {k})" if train < k else "")
                   + ": a nearest shape among so few says little about copying")
    return out
