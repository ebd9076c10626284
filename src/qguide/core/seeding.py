"""Derived random streams: every random draw is seeded from the run seed and stable keys.

A frame's stream depends only on (run seed, purpose, frame name, ...), never on the order in
which frames are processed or on the number of workers, so results are reproducible across
machines, resumed runs and parallel runs.
"""

from __future__ import annotations

import hashlib

import numpy as np


def derive_seed(seed: int, *keys) -> int:
    """A 63-bit seed from ``seed`` and any printable keys (stable across Python versions)."""
    text = "\x1f".join([str(int(seed))] + [str(k) for k in keys])
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "little") >> 1


def derive_rng(seed: int, *keys) -> np.random.Generator:
    """A NumPy Generator seeded by :func:`derive_seed`."""
    return np.random.default_rng(derive_seed(seed, *keys))
