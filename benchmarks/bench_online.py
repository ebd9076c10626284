"""Benchmark: online latency of RGB -> pattern and sparse -> dense (qguide.Sampler), batch 1.

    python benchmarks/bench_online.py                         # cpu-size networks trained at 160x120
    python benchmarks/bench_online.py --run runs/demo         # a finished run's networks (+ the Q-hat check)
    python benchmarks/bench_online.py --model indoor          # a pretrained model
    python benchmarks/bench_online.py --quick                 # fewer repeats, 640x480 only

For 640x480 and 1280x720 frames and both backends (PyTorch, onnxruntime) it times, per frame
(median of ``--repeats`` after a warm-up call), RGB -> pattern split into its steps (RGB2Q,
resampling: RGB down to RGB2Q's size and Q-hat back up, Gaussian sampling) and sparse -> dense
(resizing RGB and scattering the samples to the network's size, host-side input preparation in
the predictor - where a prior computed on the host goes - the network's forward, upsampling of
the prediction). Without ``--run``/``--model`` the networks are untrained ``cpu``-size
Pix2PixHD and FusionNet with a training size of 160x120 (the 7scenes preset): timings do not
depend on the weights. A row "full-resolution RGB2Q" shows what RGB2Q costs when it runs on the
whole frame (no resolution rule), the figure the targets were set against. Targets: RGB ->
pattern <= 50 ms and sparse -> dense <= 100 ms per 640x480 frame on 2 cores.

With ``--run RUNDIR`` it then compares, on the run's test frames, importance patterns and
reconstruction errors from Q-hat predicted at full and reduced resolution
(``--qhat-scales``, default 0.75 0.5) with the run's Table 1 interval
(:func:`qguide.simulate.compare_qhat_scales`). When the run's frames were resized from a larger
source (``data.resize``, e.g. the 7scenes preset: 640x480 Kinect frames at 160x120), it also
compares, on the source's test frames at their native size and against native ground truth,
patterns from Q-hat at the training scale (what the Sampler does) with patterns from RGB2Q run
on the whole frame, both completed the same way.

Timings on a machine shared with other jobs vary; the median of several repeats is reported, and
the load average is printed so the numbers can be judged.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))


def _untrained_model(folder: Path, train_shape=(120, 160), fraction=0.01):
    """Checkpoints of untrained cpu-size Pix2PixHD and FusionNet (timings do not depend on weights)."""
    from qguide.checkpoint import save_checkpoint
    from qguide.nets import create_model, model_kwargs

    g_kw = model_kwargs("pix2pixhd", "cpu")
    save_checkpoint(folder / "rgb2q.safetensors", create_model("pix2pixhd", size=None, **g_kw), "pix2pixhd", g_kw,
                    extra={"q_power": 0.5, "q_scale": 1.0})
    f_kw = model_kwargs("fusionnet", "cpu")
    nets = {}
    for kind in ("random", "importance"):
        nets[kind] = save_checkpoint(folder / f"recon_{kind}.safetensors", create_model("fusionnet", size=None, **f_kw),
                                     "fusionnet", f_kw)
    budget = int(round(fraction * train_shape[0] * train_shape[1]))
    return dict(rgb2q=folder / "rgb2q.safetensors", networks=nets, sampling={"sigma": 3.0, "smoothing": 0.0},
                predictor="fusionnet", train_shape=train_shape, train_budget=budget)


def _frame(h, w, seed=0):
    from qguide.data.synthetic import synthesize_frame

    f = synthesize_frame(w, h, seed=seed)
    return f.rgb, f.depth


class _NetTimer:
    """Seconds spent inside a module's forward (forward pre/post hooks)."""

    def __init__(self, module):
        self.total = 0.0
        self._t = 0.0
        self.h1 = module.register_forward_pre_hook(self._pre)
        self.h2 = module.register_forward_hook(self._post)

    def _pre(self, *_):
        self._t = time.perf_counter()

    def _post(self, *_):
        self.total += time.perf_counter() - self._t

    def close(self):
        self.h1.remove()
        self.h2.remove()


def _median(xs):
    return float(np.median(xs)) * 1e3


def _best(xs):
    return float(np.min(xs)) * 1e3


def bench(sampler, h, w, budget_fraction, repeats):
    """Per-frame milliseconds of each step (medians)."""
    rgb, depth = _frame(h, w)
    budget = max(1, int(round(budget_fraction * h * w)))
    sampler.pattern(rgb, budget)  # warm-up: loads, compiles, first-call allocations
    steps = {"rgb2q": [], "upsample": [], "sampling": [], "pattern": []}
    for _ in range(repeats):
        t = time.perf_counter()
        mask = sampler.pattern(rgb, budget)
        steps["pattern"].append(time.perf_counter() - t)
        for k in ("rgb2q", "upsample", "sampling"):
            steps[k].append(sampler.timings[k])
    sparse = sampler.sense(depth, mask)
    pred = sampler.predictor("importance")
    sampler.complete(rgb, sparse)
    timer = _NetTimer(pred.model)
    comp = {"resize": [], "host": [], "network": [], "upsample": [], "complete": []}
    for _ in range(repeats):
        timer.total = 0.0
        t = time.perf_counter()
        sampler.complete(rgb, sparse)
        comp["complete"].append(time.perf_counter() - t)
        tm = sampler.timings
        comp["resize"].append(tm["resize"])
        comp["network"].append(timer.total)
        comp["host"].append(tm["network"] - timer.total)
        comp["upsample"].append(tm["upsample"])
    timer.close()
    best = {"pattern": _best(steps["pattern"]), "complete": _best(comp["complete"])}
    return {k: _median(v) for k, v in steps.items()}, {k: _median(v) for k, v in comp.items()}, budget, best


def native_comparison(rundir, max_frames: int = 0):
    """On a run whose frames were resized from a larger source: the source's test frames at their
    native size, importance patterns from Q-hat at the training scale (the resolution rule) and at
    the frame's full resolution, each completed the same way and scored against native ground truth.

    Returns None when the run's frames are stored at their native size.
    """
    from dataclasses import replace

    from qguide.config import load_config
    from qguide.data import load_reference_split
    from qguide.data.resize import evenly
    from qguide.metrics import evaluate
    from qguide.patterns import make_pattern
    from qguide.sampler import Sampler

    cfg = load_config(Path(rundir) / "config.toml")
    d = cfg.data
    if not d.resize or d.source == "synthetic":
        return None
    if d.source == "reference":
        test = load_reference_split(d.root, "test", depth_scale=float(d.depth_scale))
    else:
        from qguide.data.formats import open_dataset

        test = open_dataset(d.source, d.root, split="test")["test"]
    cap = int(d.max_frames[2]) if len(d.max_frames) > 2 and d.max_frames[2] else len(test)
    cap = min(cap, max_frames or cap, len(test))
    frames = evenly(test, cap)
    s = Sampler.from_run(rundir, verbose=False)
    full = Sampler(replace(s.spec, train_shape=None), verbose=False)  # RGB2Q on the whole frame
    (H0, W0), B0, dt = s.spec.train_shape, s.spec.train_budget, s.spec.depth_threshold
    rows = {"training scale": [], "full resolution": []}
    s.qhat(frames[0].rgb), full.qhat(frames[0].rgb)  # load the networks before timing
    for i in range(len(frames)):
        f = frames[i]
        B = max(1, int(round(B0 / (H0 * W0) * f.shape[0] * f.shape[1])))
        p = s.sampling_for(f.shape, B)
        for label, smp in (("training scale", s), ("full resolution", full)):
            t = time.perf_counter()
            q = smp.qhat(f.rgb)
            tq = time.perf_counter() - t
            mask = make_pattern("importance", f.shape, B, q=q, sigma=p["sigma"], smoothing=p["smoothing"],
                                grid_fraction=p["grid_fraction"], border=int(p["border"]))
            y = s.complete(f.rgb, s.sense(f.depth, mask, dt))
            rows[label].append({"mask": mask, "ms": tq * 1e3,
                                **{m: evaluate(m, f.depth, y, dt) for m in ("rmse", "rel", "mad")}})
    return frames[0].shape, len(frames), rows


def _print_native(res):
    shape, n, rows = res
    a, b = rows["training scale"], rows["full resolution"]
    wins = np.mean([x["rmse"] <= y["rmse"] for x, y in zip(a, b)])
    same = np.mean([(x["mask"] & y["mask"]).sum() / x["mask"].sum() for x, y in zip(a, b)])
    print(f"\nQ-hat resolution at the source's native {shape[1]}x{shape[0]} ({n} test frames, native ground truth, "
          "same completion):\n")
    print("| RGB2Q runs at | RMSE | REL | MAD | RGB2Q [ms/frame] |\n|---|---|---|---|---|")
    for label, r in rows.items():
        print(f"| {label} | " + " | ".join(f"{np.nanmean([x[m] for x in r]):.4f}" for m in ("rmse", "rel", "mad"))
              + f" | {np.median([x['ms'] for x in r]):.1f} |")
    print(f"\ntraining-scale Q-hat is at least as good (RMSE) on {wins * 100:.0f}% of the frames; "
          f"{same * 100:.1f}% of its samples sit on the same pixels")


def _shares(d, keys, total_key):
    tot = d[total_key]
    return "  ".join(f"{k} {d[k]:.1f} ({d[k] / tot * 100:.0f}%)" for k in keys)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", default=None, help="a finished run folder (its networks; and the Q-hat check)")
    ap.add_argument("--model", default=None, help="a pretrained model name or folder")
    ap.add_argument("--sizes", default="640x480,1280x720", help="frame sizes WxH, comma-separated")
    ap.add_argument("--budget", type=float, default=0.01, help="samples as a fraction of the frame")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2, help="torch / onnxruntime threads")
    ap.add_argument("--backends", default="torch,onnxruntime")
    ap.add_argument("--qhat-scales", type=float, nargs="*", default=[0.75, 0.5])
    ap.add_argument("--quick", action="store_true", help="3 repeats, 640x480 only")
    ap.add_argument("--native-frames", type=int, default=0,
                    help="--run with resized frames: test frames at native size to compare on (0 = the run's cap)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    from qguide.sampler import Sampler, load_sampler

    if args.quick:
        args.repeats, args.sizes = 3, "640x480"
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    tmp = tempfile.TemporaryDirectory()
    if args.run or args.model:
        source = args.run or args.model
        make = lambda **kw: load_sampler(source, device="cpu", verbose=False, **kw)  # noqa: E731
    else:
        ck = _untrained_model(Path(tmp.name))
        source = "untrained cpu-size Pix2PixHD + FusionNet, training size 160x120"
        make = lambda **kw: Sampler.from_checkpoints(**ck, device="cpu", verbose=False, **kw)  # noqa: E731
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"model: {source}; {args.threads} threads; load average {load:.1f}; torch {torch.__version__}")
    s0 = make()
    print(f"training size {s0.spec.train_shape}, budget fraction {args.budget:g}, batch 1, "
          f"median of {args.repeats} after a warm-up")
    ok = True
    for backend in [b.strip() for b in args.backends.split(",") if b.strip()]:
        for w, h in sizes:
            s = make(backend=backend)
            pat, comp, budget, best = bench(s, h, w, args.budget, args.repeats)
            net = s.scale((h, w))
            qh, qw = s._net_size((h, w), net * s.qhat_scale)
            print(f"\n[{backend}] {w}x{h}, B = {budget}; RGB2Q at {qw}x{qh}, completion at "
                  f"{s._net_size((h, w), net)[1]}x{s._net_size((h, w), net)[0]}")
            print(f"  RGB -> pattern  {pat['pattern']:7.1f} ms (best {best['pattern']:.1f})   "
                  + _shares(pat, ("rgb2q", "upsample", "sampling"), "pattern"))
            print(f"  sparse -> dense {comp['complete']:7.1f} ms (best {best['complete']:.1f})   "
                  + _shares(comp, ("resize", "host", "network", "upsample"), "complete")
                  + "   (host: the predictor's input preparation, incl. a host-side prior)")
            if (w, h) == (640, 480):
                good = pat["pattern"] <= 50 and comp["complete"] <= 100
                ok &= good
                print(f"  targets (50 ms, 100 ms at 640x480): {'met' if good else 'NOT met'} by the medians, "
                      f"{'met' if best['pattern'] <= 50 and best['complete'] <= 100 else 'NOT met'} by the best")
            if backend == "torch" and s.spec.train_shape is not None:
                from dataclasses import replace

                full = Sampler(replace(s.spec, train_shape=None), device="cpu", verbose=False)  # same files
                rgb = _frame(h, w)[0]
                full.qhat(rgb)
                ts = []
                for _ in range(max(2, args.repeats // 2)):
                    full.qhat(rgb)
                    ts.append(full.timings["rgb2q"])
                print(f"  full-resolution RGB2Q ({w}x{h}, no resolution rule): {_median(ts):.1f} ms "
                      f"(best {_best(ts):.1f})")
    if args.run:
        from qguide.models import comparison_markdown
        from qguide.simulate import compare_qhat_scales

        print(f"\nQ-hat at reduced resolution on {args.run} (test split), qhat_scale 1 = the run's own patterns:\n")
        print(comparison_markdown(compare_qhat_scales(args.run, args.qhat_scales)))
        native = native_comparison(args.run, args.native_frames)
        if native is not None:
            _print_native(native)
    tmp.cleanup()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
