"""The synthetic source's options (the ``options`` of a ``data.sources`` item of format ``synthetic``).

The embedded generator is one source among the dataset formats; what it generates (how many
frames, their size, the scenes' seed) are its options, declared here once with
:func:`qguide.core.settings.setting` and checked when the configuration is loaded, as a format
checks the ``options`` of its item of ``data.sources``::

    [data]
    sources = [{format = "synthetic", options = {frames = 8, width = 64, height = 48}}]   # seed = -1: the run's seed
"""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass
from typing import Any, Mapping

from qguide.core.errors import ConfigError
from qguide.core.settings import coerce, setting


@dataclass(frozen=True)
class SyntheticOptions:
    """What :func:`qguide.data.synthetic.write_synthetic_dataset` generates for a run.

    Attributes
    ----------
    frames : int
        Number of frames, split 70 / 15 / 15 % into train / validation / test.
    width, height : int
        Frame size in pixels.
    seed : int
        Seed of the generated scenes; -1: the run's seed (``run.seed``). Fix it to vary only
        the training seed (``qguide sweep``).
    """

    frames: int = setting(60, "number of frames (70/15/15 % train/validation/test)", ge=3, le=100_000)
    width: int = setting(160, "frame width", ge=16, le=8192)
    height: int = setting(96, "frame height", ge=16, le=8192)
    seed: int = setting(-1, "seed of the generated scenes (-1 = run.seed)", ge=-1, le=2**63 - 1)

    def scene_seed(self, run_seed: int) -> int:
        """The seed the scenes are generated with: ``seed``, or ``run_seed`` where it is -1."""
        return int(run_seed) if self.seed < 0 else int(self.seed)


def synthetic_options(options: Mapping[str, Any], where: str = "options") -> SyntheticOptions:
    """The synthetic source's options from a table (the defaults of those it does not give).

    Parameters
    ----------
    options : mapping
        The ``options`` of a synthetic ``data.sources`` item (or a part of them).
    where : str
        Named in errors.

    Returns
    -------
    SyntheticOptions

    Raises
    ------
    ConfigError
        An unknown option (naming it, and the closest known one), a wrong type or a value out
        of range.

    Examples
    --------
    >>> synthetic_options({"frames": 8, "width": 64, "height": 48})
    SyntheticOptions(frames=8, width=64, height=48, seed=-1)
    """
    known = [f.name for f in dataclasses.fields(SyntheticOptions)]
    for name in options:
        if name not in known:
            hint = difflib.get_close_matches(str(name), known, n=1)
            raise ConfigError(f"{where}: unknown option {name!r} of the synthetic source"
                              + (f" (did you mean {hint[0]!r}?)" if hint else "") + f"; known: {', '.join(known)}")
    return SyntheticOptions(**{k: coerce(SyntheticOptions, k, v, f"{where}.{k}") for k, v in options.items()})
