"""Memory of the pattern functions under extreme sigma, smoothing and constraint values.

The attenuation window of Eq. 7 has side ``2 round(2.5 sigma) + 1``: built whole, sigma 1e4 asked
for 20 GB and sigma 1e6 for 182 TiB, and a 1e9-px pre-blur for 60 GiB. Now the window is cut to the
offsets a frame can reach (exactly equivalent) and blurs wider than ``max(H, W, 64)`` px are
refused. Two checks:

* ``tracemalloc`` (NumPy's allocations): the peak of each call stays within a small multiple of its
  input plus output;
* a subprocess under ``RLIMIT_AS`` (every allocation, including Numba's and SciPy's): the calls
  complete with a few hundred MB of address space above what the imports mapped.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import tracemalloc

import numpy as np
import pytest

from qguide.core.errors import ConfigError
from qguide.patterns import (
    attenuation_kernel,
    gaussian_sampling,
    gaussian_sampling_reference,
    grid_pattern,
    importance_pattern,
    make_pattern,
    random_pattern,
    smooth_map,
)
from qguide.patterns.constraints import SensorConstraints

H, W = 120, 160
Q = np.random.default_rng(0).random((H, W))
IO = Q.nbytes + H * W  # float64 input + bool output


def _peak(fn) -> int:
    fn()  # warm: compile / load the Numba cache, fill the per-thread workspace
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


EXTREME_SIGMA = {
    "gaussian sigma 1e4": lambda: gaussian_sampling(Q, 100, 1e4),
    "gaussian sigma 1e6": lambda: gaussian_sampling(Q, 100, 1e6),
    "gaussian sigma 1.7e308": lambda: gaussian_sampling(Q, 100, 1.7e308),
    "gaussian sigma 1e6, exhausted (fill)": lambda: gaussian_sampling(Q * (Q > 0.99), 1000, 1e6),
    "reference sigma 1e6": lambda: gaussian_sampling_reference(Q, 100, 1e6),
    "gaussian sigma 1e6, constraints": lambda: gaussian_sampling(
        Q, 100, 1e6, constraints=SensorConstraints(max_per_row=3, column_bands=4, max_per_band=40, min_distance=2.0)),
    "importance sigma 1e6, blur 160": lambda: importance_pattern(Q, 100, 1e6, smoothing=160.0),
    "make_pattern oracle sigma 1e9, blur 64": lambda: make_pattern("oracle", (H, W), 100, q=Q, sigma=1e9, smoothing=64.0),
    "smooth_map blur 160": lambda: smooth_map(Q, 160.0),
    "attenuation_kernel 1e6 in the frame": lambda: attenuation_kernel(1e6, (H, W)),
}
EXTREME_CONSTRAINTS = {
    "gaussian min_distance 1e9": lambda: gaussian_sampling(Q, 1, 2.0, constraints=SensorConstraints(min_distance=1e9)),
    "grid min_distance 1e300": lambda: grid_pattern((H, W), 1, constraints=SensorConstraints(min_distance=1e300)),
    "random caps 1e30": lambda: random_pattern((H, W), 100, 0, constraints=SensorConstraints(
        max_per_row=10**30, column_bands=W, max_per_band=10**30)),
}


@pytest.mark.parametrize("name", list(EXTREME_SIGMA))
def test_extreme_sigma_and_smoothing_stay_within_a_few_frames(name):
    peak = _peak(EXTREME_SIGMA[name])
    assert peak <= 10 * IO, f"{name}: peak {peak / 1e6:.1f} MB = {peak / IO:.1f} x input+output"


@pytest.mark.parametrize("name", list(EXTREME_CONSTRAINTS))
def test_extreme_constraints_stay_within_a_few_frames(name):
    # a minimum distance beyond the frame lists every offset of the (2H-1) x (2W-1) box once
    peak = _peak(EXTREME_CONSTRAINTS[name])
    assert peak <= 20 * IO, f"{name}: peak {peak / 1e6:.1f} MB = {peak / IO:.1f} x input+output"


def test_blur_beyond_the_bound_is_refused_before_allocating():
    for s in (1e9, 1e300, 161.0):
        with pytest.raises(ConfigError, match="smoothing"):
            smooth_map(Q, s)
        with pytest.raises(ConfigError, match="smoothing"):
            importance_pattern(Q, 10, 2.0, smoothing=s)
    assert smooth_map(np.ones((2, 3)), 64.0).shape == (2, 3)  # tiny frames keep blurs up to 64 px
    with pytest.raises(ConfigError, match="frame shape"):
        attenuation_kernel(1e6)  # without a frame the window is not cut: refused, not allocated


_RLIMIT_SCRIPT = textwrap.dedent(
    """
    import resource, sys
    import numpy as np
    from qguide.patterns import gaussian_sampling, gaussian_sampling_reference, importance_pattern, smooth_map
    from qguide.patterns.constraints import SensorConstraints

    q = np.random.default_rng(0).random((200, 300))
    cons = SensorConstraints(max_per_row=3, min_distance=2.0)
    gaussian_sampling(q, 50, 2.0)  # load the compiled kernels before the limit
    gaussian_sampling(q, 50, 2.0, constraints=cons)
    with open("/proc/self/statm") as fh:
        mapped = int(fh.read().split()[0]) * resource.getpagesize()
    limit = mapped + 384 * 2**20
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    for sigma in (1e4, 1e6, 1e12, 1e300):
        assert gaussian_sampling(q, 100, sigma).sum() == 100
        assert gaussian_sampling(q, 100, sigma, constraints=cons).sum() == 100
    assert gaussian_sampling_reference(q, 100, 1e6).sum() == 100
    assert importance_pattern(q, 100, 1e6, smoothing=300.0).sum() == 100
    assert gaussian_sampling(q, 1, 2.0, constraints=SensorConstraints(min_distance=1e9)).sum() == 1
    try:
        smooth_map(q, 1e9)
    except ValueError:
        pass
    try:  # the limit is real: a 1 GB array is refused
        np.ones(2**27)
    except MemoryError:
        print("ok")
    """
)


def test_under_an_address_space_limit():
    pytest.importorskip("resource")
    if not sys.platform.startswith("linux"):
        pytest.skip("reads /proc/self/statm")
    r = subprocess.run([sys.executable, "-c", _RLIMIT_SCRIPT], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]
