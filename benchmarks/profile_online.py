"""Profile ``Sampler.pattern`` and ``Sampler.complete`` with cProfile (issue #30).

    python benchmarks/profile_online.py                 # indoor model, 640x480 and 1280x720, 1% of the pixels
    python benchmarks/profile_online.py --quick         # 64x48, 2 calls (the smoke test)

For each frame size it warms the Sampler up (networks loaded, kernels compiled), then runs
``--calls`` calls of each method under cProfile and prints the functions with the most
cumulative and own time. The output is committed as ``docs/results/profile_online.txt``.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import sys


def profile(sampler, rgb, depth, budget: int, calls: int, top: int) -> str:
    """cProfile text of ``calls`` pattern and complete calls on one frame, after a warm-up call."""
    mask = sampler.pattern(rgb, budget)
    sparse = sampler.sense(depth, mask)
    sampler.complete(rgb, sparse)
    out = io.StringIO()
    for name, fn in (("pattern", lambda: sampler.pattern(rgb, budget)),
                     ("complete", lambda: sampler.complete(rgb, sparse))):
        pr = cProfile.Profile()
        pr.enable()
        for _ in range(calls):
            fn()
        pr.disable()
        out.write(f"--- Sampler.{name}, {calls} calls ---\n")
        st = pstats.Stats(pr, stream=out).strip_dirs()
        st.sort_stats("cumulative").print_stats(top)
        st.sort_stats("tottime").print_stats(top)
    return out.getvalue()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="indoor")
    ap.add_argument("--sizes", default="640x480,1280x720")
    ap.add_argument("--budget", type=float, default=0.01)
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="64x48, 2 calls")
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.calls, args.top = "64x48", 2, 5
    import torch

    torch.set_num_threads(args.threads)
    from qguide.data.synthetic import synthesize_frame
    from qguide.sensor.sampler import load_sampler

    s = load_sampler(args.model, device="cpu", verbose=False)
    print(f"model {args.model}; torch threads {args.threads}; load average {os.getloadavg()[0]:.1f}")
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        f = synthesize_frame(w, h, seed=0)
        budget = max(1, int(round(args.budget * h * w)))
        print(f"\n===== {w}x{h}, B = {budget} =====")
        print(profile(s, f.rgb, f.depth, budget, args.calls, args.top))
    return 0


if __name__ == "__main__":
    sys.exit(main())
