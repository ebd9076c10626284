"""Error measures: one :class:`Metric` object for guidance, loss and report (paper Eqs. 2-3).

The paper restricts M to a function of a sum of a pointwise term q over the N valid pixels
(``0 < y <= DT``):

* ``rmse``: q = (y - y_hat)^2,         M = sqrt(mean q)             (Eq. 2)
* ``rel``:  q = ``|y - y_hat| / y``,   M = mean q                   (Eq. 3)
* ``mad``:  q = ``|y - y_hat|``,       M = mean q

A Q map (Eq. 5, Algorithm 1 of Step 1) is the expected q under random sampling, so choosing a
metric chooses what Q measures; the training loss of every network is the mean of the same q
(:meth:`Metric.loss`). Each metric also carries how it is reported: its Table 1 column header
and number format, its unit, what q is in words (colour bars, captions), a caption for the
report, and whether it is *relative* (dimensionless, like REL) or absolute in metres (like RMSE).

Which metrics are Table 1 columns: every registered metric, in registration order (the built-ins
``rmse``, ``rel``, ``mad`` first), unless it was registered with ``column=False``
(:func:`table_metrics`). A metric named in ``sampling.metric`` or ``evaluation.metrics`` gets a
pipeline branch of its own (its Q maps, RGB2Q, sigma and networks) and Table 1 takes its column
from that branch, as the paper takes RMSE from the M = RMSE pipeline and REL from the M = REL
one. The "vs random" and "wins" comparisons are shown for the headline pair (the first absolute
and the first relative column: RMSE and REL, the paper's two) and for every metric with a branch
of its own (:func:`comparison_metrics`).

Users register their own measure with :func:`register_metric`; everything above follows::

    import numpy as np
    from qguide.metrics import register_metric

    register_metric("log_rmse",
                    q=lambda y, y_hat: (np.log(y) - np.log(np.maximum(y_hat, 1e-3))) ** 2,
                    aggregate=lambda mean_q: np.sqrt(mean_q), relative=True,
                    q_term="squared log error")

``q`` must work on NumPy arrays and on torch tensors (it is used inside Algorithm 1 on the
predictor's device and as the training loss) — write it with operators and functions that both
support, or give a separate ``torch_q``. Register it before the run starts, in the process that
runs it (worker processes import qguide afresh). Stage fingerprints hold the names and report
options of the column metrics (:func:`columns_salt`), so registering one reruns the evaluation
and what follows it, nothing else; they hold a name, not its code: re-registering a changed q
under the same name needs ``--force``.
"""

from __future__ import annotations

import difflib
import math
import numbers
import re
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from qguide.data.frame import valid_mask
from qguide.core.errors import ConfigError, ConfigTypeError, DataError


@dataclass(frozen=True)
class Metric:
    """A pointwise error term q, its aggregate M, and how the method and the report use them.

    Attributes
    ----------
    name : str
    q : callable (y, y_hat) -> q
        Pointwise term; works on NumPy arrays (and torch tensors unless ``torch_q`` is given).
    aggregate : callable (mean of q over valid pixels) -> M
    torch_q : callable, optional
        A torch version of ``q`` when ``q`` itself does not work on tensors.
    description : str
        One line shown in listings.
    relative : bool
        M is relative to the depth and dimensionless (like REL), not absolute in metres.
    column : bool
        M is a column of Table 1 (:func:`table_metrics`).
    header : str
        Table 1 column header and axis label (default the name in capitals).
    fmt : str
        Number format of its Table 1 cells (``format(value, fmt)``).
    unit : str
        Unit of M (default ``""`` when relative, ``"m"`` otherwise).
    q_term : str
        What q is, in words (Q-map colour bars and captions).
    q_unit : str
        Unit of q (default the unit of M).
    caption : str
        What the report says of its column (default the description).
    """

    name: str
    q: Callable
    aggregate: Callable[[float], float]
    torch_q: Callable | None = None
    description: str = ""
    relative: bool = False
    column: bool = True
    header: str = ""
    fmt: str = ".4f"
    unit: str | None = None
    q_term: str = ""
    q_unit: str | None = None
    caption: str = ""

    def __post_init__(self):
        fill = {"header": self.header or self.name.upper(),
                "unit": ("" if self.relative else "m") if self.unit is None else self.unit,
                "q_term": self.q_term or f"pointwise error q of {self.name.upper()}",
                "caption": self.caption or self.description or f"the registered error measure {self.name!r}"}
        fill["q_unit"] = fill["unit"] if self.q_unit is None else self.q_unit
        for k, v in fill.items():
            object.__setattr__(self, k, v)

    def pointwise(self, y, y_hat):
        """The term q of Eqs. 2-3 at every pixel (NumPy or torch, matching the input)."""
        if self.torch_q is not None and not isinstance(y, np.ndarray):
            return self.torch_q(y, y_hat)
        return self.q(y, y_hat)

    def __call__(self, y: np.ndarray, y_hat: np.ndarray, depth_threshold: float = np.inf) -> float:
        """M over the pixels with ``0 < y <= DT``; NaN when there are none."""
        return evaluate(self, y, y_hat, depth_threshold)

    def of_valid(self, y: np.ndarray, y_hat: np.ndarray) -> float:
        """M of pixels that are all valid (1-D float64 arrays): ``aggregate(mean q)``."""
        return float(self.aggregate(float(np.mean(self.pointwise(y, y_hat)))))

    def loss(self, pred, y, valid):
        """The training loss that follows M: the mean of q over the valid pixels of a batch (torch).

        Pixels outside ``valid`` get no gradient; a batch without valid pixels gives a zero loss
        (no NaN). Every network of Steps 1, 3 and 5 trains on it for its branch's M.
        """
        import torch

        pred = pred.float()
        y_safe = torch.where(valid, y.float(), torch.ones_like(pred))
        q = self.pointwise(y_safe, pred)
        q = torch.where(valid, q, torch.zeros_like(q))
        return q.sum() / valid.sum().clamp_min(1)

    def format(self, value: float) -> str:
        """A Table 1 cell: ``value`` in the metric's number format."""
        return format(value, self.fmt)

    def label(self, value: float | None = None) -> str:
        """``"RMSE [m]"`` (axis label), or ``"RMSE 1.23 m"`` with a value."""
        if value is None:
            return self.header + (f" [{self.unit}]" if self.unit else "")
        return f"{self.header} {value:.3g}" + (f" {self.unit}" if self.unit else "")

    def q_label(self) -> str:
        """Colour-bar label of a Q map of this metric: ``"Q: expected squared error [m²]"``."""
        return f"Q: expected {self.q_term}" + (f" [{self.q_unit}]" if self.q_unit else "")


def _abs(x):
    return x.abs() if hasattr(x, "abs") and not isinstance(x, np.ndarray) else np.abs(x)


METRICS: dict[str, Metric] = {}


#: what a metric name may look like: a letter, then letters, digits, ``_``, ``-`` or ``.``
_NAME = re.compile(r"^[a-z][a-z0-9_.-]{0,63}$")
#: the report options of :func:`register_metric` that are text (None = the default)
_TEXT = ("description", "header", "fmt", "unit", "q_term", "q_unit", "caption")


def register_metric(name: str, q: Callable, aggregate: Callable[[float], float] = lambda m: m,
                    torch_q: Callable | None = None, description: str = "", overwrite: bool = False, *,
                    relative: bool = False, column: bool = True, header: str = "", fmt: str = ".4f",
                    unit: str | None = None, q_term: str = "", q_unit: str | None = None,
                    caption: str = "") -> Metric:
    """Register an error measure under ``name``: its Q maps, loss, Table 1 column and captions.

    Parameters
    ----------
    name : str
        Name used in configurations (``metric = "name"``) and on the command line: a letter
        followed by up to 63 letters, digits, ``_``, ``-`` or ``.``; case-insensitive (stored
        lower-case).
    q : callable
        Pointwise term ``q(y, y_hat)`` (NumPy; and torch unless ``torch_q`` is given).
    aggregate : callable
        Turns the mean of q over valid pixels into M (identity for REL/MAD, sqrt for RMSE).
    torch_q : callable, optional
        Torch version of q for Algorithm 1 on the device and the training loss.
    description : str
        One line shown in listings.
    overwrite : bool
        Replace an existing entry.
    relative : bool
        M is relative to the depth and dimensionless, like REL (keyword only; default absolute,
        in metres, like RMSE and MAD). The first absolute and the first relative column are
        Table 1's headline pair.
    column : bool
        Give M a Table 1 column (and a column of the per-frame CSV and of ``simulate``).
    header : str
        Column header and axis label (default ``name`` in capitals).
    fmt : str
        Number format of its Table 1 cells (default ``".4f"``).
    unit : str, optional
        Unit of M (default ``""`` when relative, ``"m"`` otherwise).
    q_term : str
        What q is, in words: ``"squared error"`` (Q-map colour bars and captions).
    q_unit : str, optional
        Unit of q (default the unit of M).
    caption : str
        What the report says of its column (default ``description``).

    Returns
    -------
    Metric
        The registered entry.

    Raises
    ------
    ConfigTypeError
        ``name`` or a text option is not a string, ``q``, ``aggregate`` or ``torch_q`` is not
        callable, ``overwrite``, ``relative`` or ``column`` is not a bool.
    ConfigError
        ``name`` is malformed or already registered (and ``overwrite`` is False), or ``fmt``
        is not a number format.
    """
    if not isinstance(name, str):
        raise ConfigTypeError(f"register_metric: name must be a string, got {type(name).__name__}")
    key = name.strip().lower()
    if not _NAME.match(key):
        raise ConfigError(f"register_metric: name {name!r} must be a letter followed by up to 63 letters, "
                          "digits, '_', '-' or '.'")
    for what, fn in (("q", q), ("aggregate", aggregate)):
        if not callable(fn):
            raise ConfigTypeError(f"register_metric {key!r}: {what} must be callable, got {type(fn).__name__}")
    if torch_q is not None and not callable(torch_q):
        raise ConfigTypeError(f"register_metric {key!r}: torch_q must be callable or None, got {type(torch_q).__name__}")
    text = dict(description=description, header=header, fmt=fmt, unit=unit, q_term=q_term, q_unit=q_unit,
                caption=caption)
    _check_options(key, text, dict(overwrite=overwrite, relative=relative, column=column))
    if key in METRICS and not overwrite:
        raise ConfigError(f"metric {name!r} is already registered")
    METRICS[key] = Metric(key, q, aggregate, torch_q, relative=bool(relative), column=bool(column), **text)
    return METRICS[key]


def _check_options(key: str, text: dict, flags: dict) -> None:
    """The text and boolean options of :func:`register_metric` (one-line errors naming the option)."""
    for what, v in text.items():
        if not (isinstance(v, str) or (v is None and what in ("unit", "q_unit"))):
            raise ConfigTypeError(f"register_metric {key!r}: {what} must be a string, got {type(v).__name__}")
    for what, v in flags.items():
        if not isinstance(v, (bool, np.bool_)):
            raise ConfigTypeError(f"register_metric {key!r}: {what} must be True or False, got {v!r}")
    try:
        format(1.0, text["fmt"])
    except (ValueError, TypeError):
        raise ConfigError(f"register_metric {key!r}: fmt {text['fmt']!r} is not a number format "
                          "(e.g. '.4f')") from None


register_metric("rmse", lambda y, p: (y - p) ** 2, lambda m: math.sqrt(m) if m == m else m,
                description="root mean squared error [m]; q = (y - y_hat)^2 (Eq. 2)",
                q_term="squared error", q_unit="m²",
                caption="root mean squared error over the valid pixels, in metres (Eq. 2)")
register_metric("rel", lambda y, p: _abs(y - p) / y, description="mean relative error; q = |y - y_hat| / y (Eq. 3)",
                relative=True, q_term="relative error |y − ŷ|/y",
                caption="mean relative error |y − ŷ|/y over the valid pixels, dimensionless (Eq. 3)")
register_metric("mad", lambda y, p: _abs(y - p), description="mean absolute difference [m]; q = |y - y_hat|",
                q_term="absolute error",
                caption="mean absolute difference |y − ŷ| over the valid pixels, in metres")


def table_metrics() -> tuple[str, ...]:
    """Names of the Table 1 columns: every registered metric not registered with ``column=False``,
    in registration order (``rmse``, ``rel``, ``mad``, then the user's).

    Examples
    --------
    >>> table_metrics()[:3]
    ('rmse', 'rel', 'mad')
    """
    return tuple(k for k, m in METRICS.items() if m.column)


def columns_salt(*fields: str) -> tuple:
    """What the Table 1 columns contribute to a stage's fingerprint: ``("metrics", (name, *fields),
    ...)`` of every column metric, so registering one (or changing its ``fields``, e.g. ``fmt``)
    reruns the stages whose artifacts it shapes, and only those."""
    return ("metrics", *((k, *(getattr(METRICS[k], f) for f in fields)) for k in table_metrics()))


def in_table_order(names: Iterable[str]) -> list[str]:
    """``names`` in Table 1 order: registered metrics in registration order, the others (a table
    written by a process that had registered more) after them, sorted."""
    names = list(dict.fromkeys(names))
    return [k for k in METRICS if k in names] + sorted(n for n in names if n not in METRICS)


def headline_metrics(names: Iterable[str]) -> list[str]:
    """The headline pair of ``names``: the first absolute and the first relative metric (RMSE and
    REL, the two columns of the paper's Table 1); a name that is not registered counts as absolute.

    Examples
    --------
    >>> headline_metrics(table_metrics())
    ['rmse', 'rel']
    """
    names = in_table_order(names)
    rel = [n for n in names if n in METRICS and METRICS[n].relative]
    absolute = [n for n in names if n not in rel]
    return in_table_order(absolute[:1] + rel[:1])


def comparison_metrics(names: Iterable[str], branches: Iterable[str] = ()) -> list[str]:
    """Columns of Table 1 that get the "vs random" and "wins" comparisons: the headline pair and
    every metric of ``names`` with a pipeline branch of its own (``branches``)."""
    names = in_table_order(names)
    branched = set(branches)
    return in_table_order(headline_metrics(names) + [n for n in names if n in branched])


def metric_or_default(name: str) -> Metric:
    """The registered metric ``name``, or a stand-in with the default report options (a table
    written by a process that had registered a metric this one has not)."""
    key = str(name).strip().lower()
    return METRICS.get(key) or Metric(key, _abs, lambda m: m, unit="")


def get_metric(name: str | Metric) -> Metric:
    """Look up a registered metric by name (case-insensitive).

    Raises
    ------
    ConfigTypeError
        ``name`` is neither a string nor a :class:`Metric`.
    ConfigError
        No metric of that name; the message suggests the closest names and lists the known ones.
    """
    if isinstance(name, Metric):
        return name
    if not isinstance(name, str):
        raise ConfigTypeError(f"metric must be a name (str) or a Metric, got {type(name).__name__}")
    key = name.strip().lower()
    if key in METRICS:
        return METRICS[key]
    close = difflib.get_close_matches(key, sorted(METRICS), n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    raise ConfigError(f"unknown metric {name!r}{hint} (known: {', '.join(sorted(METRICS))})")


def _threshold(depth_threshold) -> float:
    if isinstance(depth_threshold, (bool, np.bool_)) or not isinstance(depth_threshold, numbers.Real):
        raise ConfigTypeError(f"depth_threshold must be a number of metres, got {type(depth_threshold).__name__}")
    dt = float(depth_threshold)
    if not dt > 0:  # also NaN
        raise ConfigError(f"depth_threshold must be > 0 metres, got {depth_threshold!r}")
    return dt


def _pair(y, y_hat) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth and prediction as float64 arrays of one shape; bad values raise."""
    arrays = []
    for what, a in (("ground truth", y), ("prediction", y_hat)):
        a = np.asarray(a)
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)
                or a.dtype == np.bool_):
            raise ConfigTypeError(f"{what} must be a real numeric array, got dtype {a.dtype}")
        arrays.append(a.astype(np.float64, copy=False))
    y, y_hat = arrays
    if y.shape != y_hat.shape:
        raise ConfigError(f"prediction is {y_hat.shape} but ground truth is {y.shape}")
    with np.errstate(invalid="ignore"):
        if np.any(y < 0):
            raise DataError(f"ground truth holds {int(np.sum(y < 0))} negative depths (0 or NaN mean no ground truth)")
    if np.any(np.isposinf(y)):
        raise DataError(f"ground truth holds {int(np.sum(np.isposinf(y)))} infinite depths")
    return y, y_hat


def evaluate(metric: str | Metric, y: np.ndarray, y_hat: np.ndarray, depth_threshold: float = np.inf) -> float:
    """Aggregate M of ``metric`` over the pixels with ``0 < y <= DT`` (paper Eqs. 2-3).

    Parameters
    ----------
    metric : str or Metric
        A registered metric (:func:`get_metric`).
    y : array_like
        Ground-truth depth in metres; 0 or NaN = no ground truth.
    y_hat : array_like, same shape as ``y``
        Predicted depth in metres.
    depth_threshold : float
        DT in metres (> 0; ``inf`` = no limit).

    Returns
    -------
    float
        M; NaN when no pixel is valid. A NaN or infinite prediction at a valid pixel makes M
        NaN or infinite (it is never skipped).

    Raises
    ------
    ConfigError
        Unknown metric, shapes differ, DT not > 0.
    ConfigTypeError
        Non-numeric arrays or DT.
    DataError
        Negative or infinite ground truth.

    Examples
    --------
    >>> evaluate("mad", [[1.0, 2.0]], [[1.5, 2.0]])
    0.25
    """
    m = get_metric(metric)
    dt = _threshold(depth_threshold)
    y, y_hat = _pair(y, y_hat)
    valid = valid_mask(y, dt)
    if not valid.any():
        return float("nan")
    return m.of_valid(y[valid], y_hat[valid])


#: the per-frame extras of :func:`depth_metrics` beside the Table 1 columns
EXTRA_DEPTH_METRICS = ("mae", "irmse", "delta1", "delta2", "delta3")


def depth_metrics(y: np.ndarray, y_hat: np.ndarray, depth_threshold: float = np.inf) -> dict[str, float]:
    """Every Table 1 column (:func:`table_metrics`) and the usual depth-completion extras over
    ``0 < y <= DT``.

    The columns are RMSE, REL, MAD and every metric registered since; the extras MAE (= MAD) in
    metres, iRMSE in 1/km and the threshold accuracies ``delta < 1.25^k`` for k = 1, 2, 3 (share
    of pixels with ``max(y/y_hat, y_hat/y) < 1.25^k``); a registered metric of the same name as
    an extra takes its place.

    Parameters
    ----------
    y, y_hat, depth_threshold
        As for :func:`evaluate`.

    Returns
    -------
    dict
        The columns in registration order, then ``mae, irmse, delta1, delta2, delta3``; every
        value NaN when no pixel is valid.

    Raises
    ------
    ConfigError, ConfigTypeError, DataError
        As for :func:`evaluate`.
    """
    dt = _threshold(depth_threshold)
    y, y_hat = _pair(y, y_hat)
    valid = valid_mask(y, dt)
    columns = table_metrics()
    if not valid.any():
        return dict.fromkeys((*columns, *(k for k in EXTRA_DEPTH_METRICS if k not in columns)), float("nan"))
    yv, pv = y[valid], y_hat[valid]
    out = {k: METRICS[k].of_valid(yv, pv) for k in columns}
    eps = 1e-6
    inv = 1000.0 / np.maximum(yv, eps) - 1000.0 / np.maximum(pv, eps)
    ratio = np.maximum(yv / np.maximum(pv, eps), np.maximum(pv, eps) / yv)
    extras = {"mae": float(np.mean(np.abs(yv - pv))), "irmse": float(np.sqrt(np.mean(inv**2))),
              "delta1": float(np.mean(ratio < 1.25)), "delta2": float(np.mean(ratio < 1.25**2)),
              "delta3": float(np.mean(ratio < 1.25**3))}
    for k, v in extras.items():
        out.setdefault(k, v)
    return out
