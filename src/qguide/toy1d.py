"""The 1-D toy example of the paper (Fig. 2): error-based adaptive sampling of a signal.

A piecewise-smooth 1-D signal, B = 15 samples, linear interpolation as P. Random patterns give
reconstructions whose pointwise squared errors q^j average to Q (Eq. 5); Gaussian sampling of Q
(Eqs. 6-7, here on a 1 x N map) gives an adaptive pattern that concentrates samples where the
signal is hard to interpolate. The paper reports a mean RMSE of 0.392 for random patterns and
0.075 for the Q-guided one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qguide.patterns.gaussian import gaussian_sampling
from qguide.patterns.random import as_generator


def toy_signal(n: int = 300) -> np.ndarray:
    """A deterministic piecewise-smooth signal on [0, 1]: a slow wave, two steep ramps and a spike.

    Scaled so that random 15-sample patterns give a mean RMSE close to the paper's 0.392.
    """
    x = np.linspace(0.0, 1.0, n)
    y = 1.0 + 0.2 * np.sin(2 * np.pi * x)
    y += 1.5 * np.clip((x - 0.30) / 0.02, 0.0, 1.0)
    y -= 2.0 * np.clip((x - 0.62) / 0.02, 0.0, 1.0)
    y += 1.2 * np.exp(-0.5 * ((x - 0.82) / 0.02) ** 2)
    return 1.07 * y


def interpolate_1d(samples: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``y`` from the sample indices (constant beyond the end samples)."""
    idx = np.sort(np.asarray(samples))
    return np.interp(np.arange(y.size), idx, y[idx])


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


@dataclass
class ToyResult:
    y: np.ndarray
    random_patterns: list  # sample indices of each random pattern
    random_recons: np.ndarray  # (J, n)
    q_terms: np.ndarray  # (J, n) pointwise squared errors
    Q: np.ndarray  # (n,)
    adaptive: np.ndarray  # sample indices of the Q-guided pattern
    adaptive_recon: np.ndarray
    random_rmse: float  # mean over the J random patterns
    adaptive_rmse: float
    sigma: float


def run_toy(budget: int = 15, J: int = 200, sigma: float = 6.0, n: int = 300, rng=0) -> ToyResult:
    """Run the toy: Q from ``J`` random patterns, then Gaussian sampling of Q.

    Parameters
    ----------
    budget : int
        B (15 in the paper).
    J : int
        Random patterns used to estimate Q.
    sigma : float
        Attenuation width of Gaussian sampling, in samples.
    n : int
        Signal length.
    rng : Generator or int
        Seed of the random patterns.
    """
    rng = as_generator(rng)
    y = toy_signal(n)
    pats, recons = [], []
    for _ in range(J):
        s = rng.choice(n, size=budget, replace=False)
        pats.append(np.sort(s))
        recons.append(interpolate_1d(s, y))
    recons = np.asarray(recons)
    q = (recons - y) ** 2
    Q = q.mean(axis=0)
    mask = gaussian_sampling(Q[None, :], budget, sigma, grid_fraction=0.0)
    adaptive = np.flatnonzero(mask[0])
    recon = interpolate_1d(adaptive, y)
    return ToyResult(
        y=y,
        random_patterns=pats,
        random_recons=recons,
        q_terms=q,
        Q=Q,
        adaptive=adaptive,
        adaptive_recon=recon,
        random_rmse=float(np.mean([rmse(r, y) for r in recons])),
        adaptive_rmse=rmse(recon, y),
        sigma=sigma,
    )


def plot_toy(result: ToyResult, path, n_show: int = 7) -> None:
    """Draw the four panels of paper Fig. 2 and save them (PNG) atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qguide.core.atomic import atomic_path

    x = np.arange(result.y.size)
    fig, ax = plt.subplots(2, 2, figsize=(10, 6.5))
    a = ax[0, 0]
    a.plot(x, result.y, color="tab:blue", lw=2, label="signal y")
    for r in result.random_recons[:n_show]:
        a.plot(x, r, lw=0.8, alpha=0.7)
    a.set_title(f"(a) non-adaptive: random patterns, mean RMSE = {result.random_rmse:.3f}")
    a = ax[0, 1]
    for qq in result.q_terms[:n_show]:
        a.plot(x, qq, lw=0.8, alpha=0.6)
    a.plot(x, result.Q, color="black", lw=2, label="Q")
    a.set_title("(b) pointwise errors q^j and their mean Q")
    a.legend()
    a = ax[1, 0]
    a.plot(x, result.Q, color="black", lw=1.5)
    a.plot(result.adaptive, result.Q[result.adaptive], "o", color="red")
    a.set_title(f"(c) adaptive pattern from Q (Gaussian sampling, sigma={result.sigma:g})")
    a = ax[1, 1]
    a.plot(x, result.y, color="tab:blue", lw=2)
    a.plot(x, result.adaptive_recon, color="red", lw=1.2)
    a.plot(result.adaptive, result.y[result.adaptive], "o", color="red")
    a.set_title(f"(d) adaptive sampling, RMSE = {result.adaptive_rmse:.3f}")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)
