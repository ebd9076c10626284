"""The grid share a run used, shared by the pipeline (:mod:`qguide.pipeline.run`) and the model
files (:mod:`qguide.sensor.spec`); a leaf module, so that neither imports the other for it."""

from __future__ import annotations

#: the coarse grid's share of B in the paper (Step 4)
PAPER_GRID_FRACTION = 0.05


def recorded_grid_fraction(chosen: dict, configured) -> float:
    """The grid share of a kind's entry in ``sigma.json``: the one the sigma stage recorded, or,
    for a file written before the share was recorded, the configured ``sampling.grid_fraction``
    (the paper's share where that is ``"auto"``)."""
    if "grid_fraction" in chosen:
        return float(chosen["grid_fraction"])
    return PAPER_GRID_FRACTION if configured == "auto" else float(configured)
