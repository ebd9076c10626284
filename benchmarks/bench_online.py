"""Benchmark: online latency of RGB -> pattern and sparse -> dense (qguide.Sampler), batch 1.

    python benchmarks/bench_online.py                         # the shipped indoor model, 640x480 and 1280x720
    python benchmarks/bench_online.py --untrained             # untrained cpu-size networks trained at 160x120
    python benchmarks/bench_online.py --run runs/demo         # a finished run's networks (+ the Q-hat check)
    python benchmarks/bench_online.py --quick                 # fewer repeats, 640x480 only, torch only
    python benchmarks/bench_online.py --sizes 64x48 --repeats 2 --stream-frames 3   # the smoke test's size

For 640x480 and 1280x720 frames, 1% of the pixels, it times per frame (p50 and p95 of
``--repeats`` after a warm-up call) RGB -> pattern split into its steps (``Sampler.timings``:
RGB2Q, the pre-blur at Q-hat's resolution with the resampling, Gaussian sampling; and ``plain``,
the same rule by plain steps: scipy's blur, cv2's resize and Gaussian sampling of the full-size
map, timed in the same run and checked to give the identical pattern) and
sparse -> dense (the whole
``Sampler.complete`` call, with every step its ``timings`` reports and the network's forward
measured by hooks: whatever the completion does, the same code times it). ``pattern cpu`` and
``complete cpu`` are the process's CPU seconds for the call (all its threads): with
``--threads 1`` the figure least disturbed by other jobs on a shared machine. Then
``Sampler.stream`` runs ``--stream-frames`` frames arriving at ``--fps`` (RGB2Q one frame ahead
in a worker thread) and its latency and frame-interval percentiles are printed.

A fixed reference computation (``scipy.ndimage.gaussian_filter`` of a fixed 480x640 float64 map
with sigma 8 px, the pre-blur the 640x480 pattern used before issue #30; single-threaded) is
timed before every frame size, and each figure is also given as a ratio to its p50: on another
machine, or under other load, the ratios compare where the milliseconds do not. On a CUDA
machine (``--device auto``, the default) every size is timed on the CPU and on the GPU.

The learned two-pass kind (``twopass``, issue #27) is timed too: the first pass
(``Sampler.first_pass``, which starts the translator's RGB-only guide in a worker thread), the
sensor measuring it (simulated: the first pass's share of a frame time at ``--fps``), then from its
returns the second pass (``Sampler.pattern(kind="twopass", first=...)``: what is left of the guide,
the interpolation of the first pass and the rule's map, the ``rgbd2q`` translator's forward, both at
the training scale when the frame is larger, the map's blur and resampling to the frame, Gaussian
sampling of the rest), and the same second pass with the guide inside it (not started ahead), with
the model's translator or, when it has none, an untrained ``cpu``-size one (``--no-twopass`` skips it).

Targets of issue #30 (p50, 2 cores): RGB -> pattern <= 15 ms at 640x480 and <= 33 ms at
1280x720; sparse -> dense <= 33 ms and <= 66 ms; issue #27: the second pass <= 50 ms at 640x480.
Without ``--run``/``--model`` ... see
``--untrained``: untrained ``cpu``-size Pix2PixHD and FusionNet with a training size of 160x120
(timings do not depend on the weights). A row "full-resolution RGB2Q" shows what RGB2Q costs
on the whole frame (no resolution rule).

With ``--run RUNDIR`` it then compares, on the run's test frames, importance patterns and
reconstruction errors from Q-hat predicted at full and reduced resolution
(``--qhat-scales``, default 0.75 0.5) with the run's Table 1 interval
(:func:`qguide.sensor.simulate.compare_qhat_scales`). When the run's frames were resized from a larger
source (``data.resize``, e.g. the 7scenes preset: 640x480 Kinect frames at 160x120), it also
compares, on the source's test frames at their native size and against native ground truth,
patterns from Q-hat at the training scale (what the Sampler does) with patterns from RGB2Q run
on the whole frame, both completed the same way.

Timings on a machine shared with other jobs vary: the load average is printed, and the ratio to
the reference computation is the figure to compare. Exits 1 when a target of a size it has is
missed by the p50 on the CPU.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _untrained_model(folder: Path, train_shape=(120, 160), fraction=0.01):
    """Checkpoints of untrained cpu-size Pix2PixHD and FusionNet (timings do not depend on weights)."""
    from qguide.core.checkpoint import save_checkpoint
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
    """Seconds spent inside a module's forward (forward pre/post hooks; on CUDA synchronised)."""

    def __init__(self, module, device: str = "cpu"):
        self.total = 0.0
        self._t = 0.0
        self._device = device
        self.h1 = module.register_forward_pre_hook(self._pre)
        self.h2 = module.register_forward_hook(self._post)

    def _pre(self, *_):
        _sync(self._device)
        self._t = time.perf_counter()

    def _post(self, *_):
        _sync(self._device)
        self.total += time.perf_counter() - self._t

    def close(self):
        self.h1.remove()
        self.h2.remove()


def _pct(xs) -> tuple[float, float]:
    """(p50, p95) in milliseconds."""
    a = np.asarray(xs, dtype=np.float64) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 95))


def _median(xs):
    return float(np.median(xs)) * 1e3


def _best(xs):
    return float(np.min(xs)) * 1e3


_REF_MAP = None


def reference_seconds(repeats: int = 5, clock=time.perf_counter) -> list[float]:
    """Seconds of the fixed reference computation: a sigma-8 Gaussian filter of a fixed 480x640 map.

    ``clock``: ``time.perf_counter`` (wall) or ``time.process_time`` (CPU)."""
    from scipy.ndimage import gaussian_filter

    global _REF_MAP
    if _REF_MAP is None:
        _REF_MAP = np.random.default_rng(30).random((480, 640))
    out = []
    for _ in range(repeats):
        t = clock()
        gaussian_filter(_REF_MAP, 8.0, mode="nearest")
        out.append(clock() - t)
    return out


def _sync(device: str):
    if device.startswith("cuda"):
        import torch

        torch.cuda.synchronize()


def bench(sampler, h, w, budget_fraction, repeats, device: str = "cpu"):
    """Per-frame seconds of every step: ``{"pattern": {step: [s, ...]}, "complete": {...}}`` and B.

    The steps are ``Sampler.timings`` after each call (whatever keys the call reports) plus the
    wall time of the whole call; for the completion also ``forward``, the network's forward
    (hooks), when the predictor has a network.
    """
    rgb, depth = _frame(h, w)
    budget = max(1, int(round(budget_fraction * h * w)))
    sampler.pattern(rgb, budget)  # warm-up: loads, compiles, first-call allocations
    pat: dict[str, list] = {"pattern": []}
    pat["pattern cpu"] = []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        mask = sampler.pattern(rgb, budget)
        _sync(device)
        pat["pattern"].append(time.perf_counter() - t)
        pat["pattern cpu"].append(time.process_time() - c)
        for k, v in sampler.timings.items():
            pat.setdefault(k, []).append(v)
    plain, same = _plain_pattern(sampler, rgb, budget, repeats, mask, device)
    sparse = sampler.sense(depth, mask)
    sampler.complete(rgb, sparse, budget=budget)
    net = sampler.native_predictor() if sampler.last_network[:1] == ["native"] else sampler.predictor("importance")
    model = getattr(net, "model", None)
    timer = _NetTimer(model, device) if model is not None else None
    comp: dict[str, list] = {"complete": [], "complete cpu": []}
    for _ in range(repeats):
        if timer is not None:
            timer.total = 0.0
        t, c = time.perf_counter(), time.process_time()
        sampler.complete(rgb, sparse, budget=budget)
        _sync(device)
        comp["complete"].append(time.perf_counter() - t)
        comp["complete cpu"].append(time.process_time() - c)
        for k, v in sampler.timings.items():
            comp.setdefault(k, []).append(v)
        if timer is not None:
            comp.setdefault("forward", []).append(timer.total)
    if timer is not None:
        timer.close()
    pat["plain"] = plain
    return {"pattern": pat, "complete": comp, "same": same}, budget


def _plain_pattern(sampler, rgb, budget, repeats, mask, device):
    """Seconds of the pattern by plain steps (Q-hat blurred at its own resolution by scipy, resized
    to the frame by cv2 into a full-size map, Gaussian sampling), and whether it is the Sampler's."""
    from qguide.patterns import make_pattern
    from qguide.patterns.resample import upsample_smooth_reference

    h, w = rgb.shape[:2]
    p = sampler.sampling_for((h, w), budget)

    def plain():
        small = sampler.qhat(rgb, at="rgb2q")
        q = small if small.shape == (h, w) else upsample_smooth_reference(small, (h, w), p["smoothing"])
        return make_pattern("importance", (h, w), budget, q=q, sigma=p["sigma"],
                            smoothing=p["smoothing"] if small.shape == (h, w) else 0.0,
                            grid_fraction=p["grid_fraction"], border=int(p["border"]))

    same = bool(np.array_equal(plain(), mask))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        plain()
        _sync(device)
        ts.append(time.perf_counter() - t)
    return ts, same


def twopass_sampler(sampler, folder: Path, backend: str, device: str):
    """A Sampler of the same model for the learned two-pass kind, and where its translator comes from.

    A model without an ``rgbd2q`` translator gets an untrained ``cpu``-size one (timings do not
    depend on the weights) and twopass's sampling of the issue (sigma of Q-hat's, blur 1 px, a
    first pass of half of B). A model whose run kept the rule's map for ``twopass`` (the shipped
    ``indoor``: ``map = "rule"``) is timed with its learned map, at the sampling its check recorded
    for it: the second pass that runs the translator is what this benchmark times."""
    from dataclasses import replace

    from qguide.core.atomic import read_json
    from qguide.sensor.sampler import Sampler

    spec = sampler.spec
    if "rgbd2q" in spec.translators:
        mine = dict(spec.kind_sampling.get("twopass", {}))
        if mine.pop("map", None) == "rule":
            rec = Path(str(spec.source)) / "sigma_rgbd2q.json"
            learned = read_json(rec).get("twopass_map_check", {}).get("learned_sampling") if rec.is_file() else None
            spec = replace(spec, kind_sampling={**spec.kind_sampling, "twopass": learned or mine})
            return Sampler(spec, backend=backend, device=device, verbose=False), "the model's rgbd2q, its learned map"
        return Sampler(spec, backend=backend, device=device, verbose=False), "the model's rgbd2q"
    ck = folder / "rgbd2q.safetensors"
    if not ck.is_file():
        from qguide.core.checkpoint import save_checkpoint
        from qguide.rgb2q.translators import create_translator

        model = create_translator("rgbd2q", size="cpu")
        save_checkpoint(ck, model, "rgbd2q", model.init_kwargs, extra={"q_power": 0.25, "q_scale": 1.0})
    chosen = {"sigma": float(sampler.sampling["sigma"]), "smoothing": 1.0, "grid_fraction": 0.5}
    spec = replace(spec, translators={"rgbd2q": ck}, kind_sampling={**spec.kind_sampling, "twopass": chosen})
    return Sampler(spec, backend=backend, device=device, verbose=False), "an untrained cpu-size rgbd2q"


def bench_twopass(sampler, h, w, budget_fraction, repeats, device: str = "cpu", fps: float = 30.0) -> dict:
    """Per-frame seconds of the two passes of ``twopass``, as a scanning sensor runs them.

    ``first pass``: :meth:`Sampler.first_pass` given the frame, which starts the RGB-only guide of
    the translator in a worker thread (:mod:`qguide.sensor.guide_ahead`). The sensor then measures
    the first pass; it is simulated as taking the first pass's share of a frame time at ``fps``
    (``share / fps``: the points of the frame measured at an even rate; ``sensor`` below), and the
    guide runs in that time. ``second pass``: from the returns to the full pattern
    (``Sampler.pattern(kind="twopass", first=...)``), with its steps: ``guide wait`` what was left of
    the guide when the returns came, ``interpolation + rule map`` the interpolation of the first
    pass, the rule's map and the map's factor, ``rgbd2q`` the translator's forward (its body; the
    guide's map given), all at the training scale when the frame is larger
    (:mod:`qguide.sensor.twopass_scale`); ``blur + resample`` the map's pre-blur at its own resolution
    and its resampling to the frame (0 at the training scale); ``sampling`` Gaussian sampling of the
    rest. ``second pass, guide inside``: the same call, after the same simulated sensor, when the
    guide is not started ahead (``first_pass(..., ahead=False)``); its pattern is checked to be the
    same."""
    from qguide.patterns.kinds import get_kind

    rgb, depth = _frame(h, w)
    budget = max(1, int(round(budget_fraction * h * w)))
    sensor_s = sampler.sampling_for((h, w), budget, "twopass")["grid_fraction"] / float(fps)
    measured = sampler.sense(depth, sampler.first_pass(rgb, budget, "twopass"))
    sampler.pattern(rgb, budget, "twopass", first=measured)  # warm-up: loads the translator
    timer = _NetTimer(sampler._translator("twopass").net, device)  # what runs the forward passes
    out: dict[str, list] = {"second pass": [], "second pass cpu": [], "first pass": [], "sensor": []}
    masks = {}
    for ahead in (False, True):
        for _ in range(repeats):
            t0 = time.perf_counter()
            first = sampler.first_pass(rgb, budget, "twopass", ahead=ahead)
            t1 = time.perf_counter()
            measured = sampler.sense(depth, first)  # the sensor's part: not timed
            time.sleep(max(0.0, t0 + sensor_s - time.perf_counter()))  # both ways: the same idle time before
            timer.total = 0.0
            t, c = time.perf_counter(), time.process_time()
            mask = sampler.pattern(rgb, budget, "twopass", first=measured)
            _sync(device)
            if not ahead:
                out.setdefault("second pass, guide inside", []).append(time.perf_counter() - t)
                continue
            out["second pass"].append(time.perf_counter() - t)
            out["second pass cpu"].append(time.process_time() - c)
            out["first pass"].append(t1 - t0)
            out["sensor"].append(t - t1)
            waited = sampler.timings.get("guide wait", 0.0)
            out.setdefault("guide wait", []).append(waited)
            out.setdefault("interpolation + rule map", []).append(sampler.timings["map"] - timer.total - waited)
            out.setdefault("rgbd2q", []).append(timer.total)
            out.setdefault("blur + resample", []).append(sampler.timings.get("upsample", 0.0))
            out.setdefault("sampling", []).append(sampler.timings["sampling"])
        masks[ahead] = mask
    timer.close()
    assert int(mask.sum()) == budget and not (first & ~mask).any()
    assert np.array_equal(masks[False], masks[True]), "the guide computed ahead changed the pattern"
    return out


def bench_stream(sampler, h, w, budget_fraction, n_frames: int, fps: float, check: str = "sequence"):
    """``Sampler.stream`` over ``n_frames`` distinct frames arriving at ``fps`` with the self-check ``check``
    (``"sequence"``: the running decision, ``"background"``: the same with the later checks in a
    worker thread, ``"frame"``: every frame): its StreamStats summary and the
    number of frames the self-check ran on."""
    frames = [_frame(h, w, seed=i) for i in range(n_frames)]
    budget = max(1, int(round(budget_fraction * h * w)))
    list(sampler.stream([f[0] for f in frames[:1]], budget))  # warm-up

    def camera():
        t0 = time.perf_counter()
        for i, (rgb, _) in enumerate(frames):
            wait = t0 + i / fps - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            yield rgb

    sense = lambda i, m: sampler.sense(frames[i][1], m)  # noqa: E731
    checked = sum(r.checked for r in sampler.stream(camera(), budget, sense=sense, check=check))
    return sampler.stream_stats.summary(), checked


def native_comparison(rundir, max_frames: int = 0):
    """On a run whose frames were resized from a larger source: the source's test frames at their
    native size, importance patterns from Q-hat at the training scale (the resolution rule) and at
    the frame's full resolution, each completed the same way and scored against native ground truth.

    Returns None when the run's frames are stored at their native size.
    """
    from dataclasses import replace

    from qguide.core.config import load_config
    from qguide.data import load_reference_split
    from qguide.data.resize import evenly
    from qguide.metrics import evaluate
    from qguide.patterns import make_pattern
    from qguide.sensor.sampler import Sampler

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


def identity_check(sampler, files, sizes, budget_fraction) -> list[tuple[int, int, int, int]]:
    """On real RGB files, resized to each (W, H) unless already that size: how many frames give the
    same importance pattern by ``Sampler.pattern`` and by the plain steps (:func:`_plain_pattern`).

    Returns ``[(W, H, identical, frames), ...]``.
    """
    import cv2

    rows = []
    for w, h in sizes:
        budget = max(1, int(round(budget_fraction * h * w)))
        same = 0
        for fn in files:
            rgb = cv2.cvtColor(cv2.imread(str(fn), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            if rgb.shape[:2] != (h, w):
                rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_LINEAR)
            mask = sampler.pattern(rgb, budget)
            same += _plain_pattern(sampler, rgb, budget, 0, mask, "cpu")[1]
        rows.append((w, h, same, len(files)))
    return rows


#: issue #30's targets, p50 ms on 2 cores: (RGB -> pattern, sparse -> dense) by frame (W, H)
TARGETS = {(640, 480): (15.0, 33.0), (1280, 720): (33.0, 66.0)}
#: issue #27's target, p50 ms on 2 cores: the second pass of ``twopass`` by frame (W, H)
TWOPASS_TARGETS = {(640, 480): 50.0}


def _row(name, xs, ref_ms):
    p50, p95 = _pct(xs)
    return f"    {name:<12} p50 {p50:8.2f} ms  p95 {p95:8.2f} ms   ({p50 / ref_ms:5.2f}x reference)"


def _print_stage(label, steps, total, ref_ms, ref_cpu_ms):
    print(f"  {label}")
    print(_row(total, steps[total], ref_ms))
    for k, v in steps.items():
        if k != total:
            print(_row(k, v, ref_cpu_ms if k.endswith(" cpu") else ref_ms))


def _full_res_rgb2q(s, h, w, repeats):
    from dataclasses import replace

    from qguide.sensor.sampler import Sampler

    full = Sampler(replace(s.spec, train_shape=None), device="cpu", verbose=False)  # same files
    rgb = _frame(h, w)[0]
    full.qhat(rgb)
    ts = []
    for _ in range(max(2, repeats // 2)):
        full.qhat(rgb)
        ts.append(full.timings["rgb2q"])
    print(f"  full-resolution RGB2Q ({w}x{h}, no resolution rule): {_median(ts):.1f} ms (best {_best(ts):.1f})")


def _one_size(make, backend, device, w, h, args) -> bool:
    """Times one configuration and prints it; True when the targets of its size (if any) are met."""
    s = make(backend=backend, device=device)
    ref, ref_cpu = reference_seconds(args.ref_repeats), reference_seconds(args.ref_repeats, time.process_time)
    res, budget = bench(s, h, w, args.budget, args.repeats, device)
    if args.twopass:
        tp, tp_source = twopass_sampler(s, Path(args.tmp), backend, device)
        res["twopass"] = bench_twopass(tp, h, w, args.budget, args.repeats, device, args.fps)
    ref += reference_seconds(args.ref_repeats)  # before and after: the load the figures saw
    ref_cpu += reference_seconds(args.ref_repeats, time.process_time)
    ref_ms, ref_cpu_ms = _pct(ref)[0], _pct(ref_cpu)[0]
    net = s.scale((h, w))
    qh, qw = s._net_size((h, w), net * s.qhat_scale)
    print(f"\n[{backend}, {device}] {w}x{h}, B = {budget}; RGB2Q at {qw}x{qh}; reference computation "
          f"p50 {ref_ms:.2f} ms (p95 {_pct(ref)[1]:.2f}; CPU p50 {ref_cpu_ms:.2f} ms)")
    _print_stage("RGB -> pattern (plain: the same rule by plain steps, timed in the same run; patterns "
                 f"{'identical' if res['same'] else 'DIFFERENT'})", res["pattern"], "pattern", ref_ms, ref_cpu_ms)
    _print_stage("sparse -> dense (Sampler.complete; forward: the network's own)", res["complete"], "complete",
                 ref_ms, ref_cpu_ms)
    good = True
    if args.twopass:
        _print_stage(f"first pass -> second pass of twopass ({tp_source}; from the first pass's returns: "
                     "interpolation, rgbd2q, Gaussian sampling of the rest; the guide started by first_pass "
                     f"while the sensor measures the first pass, simulated as its share of a frame at "
                     f"{args.fps:g} Hz)", res["twopass"], "second pass", ref_ms, ref_cpu_ms)
        if (w, h) in TWOPASS_TARGETS and device == "cpu":
            t2, p2 = TWOPASS_TARGETS[(w, h)], _pct(res["twopass"]["second pass"])[0]
            good &= p2 <= t2
            print(f"  target (p50 <= {t2:g} ms): second pass {'met' if p2 <= t2 else 'NOT met'} ({p2:.1f})")
    if (w, h) in TARGETS and device == "cpu":
        tp, tc = TARGETS[(w, h)]
        p, c = _pct(res["pattern"]["pattern"])[0], _pct(res["complete"]["complete"])[0]
        good &= p <= tp and c <= tc  # and the second pass's target above
        print(f"  targets (p50 <= {tp:g} ms, {tc:g} ms): pattern {'met' if p <= tp else 'NOT met'} ({p:.1f}), "
              f"dense {'met' if c <= tc else 'NOT met'} ({c:.1f})")
    if args.stream_frames > 1:
        for check in ("frame", "sequence", "background"):
            st, checked = bench_stream(s, h, w, args.budget, args.stream_frames, args.fps, check)
            print(f"  Sampler.stream, {args.stream_frames} frames at {args.fps:g} fps, with completion "
                  f"(RGB2Q one frame ahead), check={check!r}: self-check on {checked} of {args.stream_frames} frames")
            for k, v in st.items():
                print(f"    {k:<10} p50 {v['p50']:8.2f} ms  p95 {v['p95']:8.2f} ms   "
                      f"({v['p50'] / ref_ms:5.2f}x reference)")
    if backend == "torch" and device == "cpu" and s.spec.train_shape is not None and args.full_res:
        _full_res_rgb2q(s, h, w, args.repeats)
    return good


def _devices(choice: str) -> list[str]:
    import torch

    if choice == "auto":
        return ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    return [d.strip() for d in choice.split(",") if d.strip()]


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", default=None, help="a finished run folder (its networks; and the Q-hat check)")
    ap.add_argument("--model", default="indoor", help="a pretrained model name or folder (default: indoor)")
    ap.add_argument("--untrained", action="store_true", help="untrained cpu-size networks trained at 160x120")
    ap.add_argument("--sizes", default="640x480,1280x720", help="frame sizes WxH, comma-separated")
    ap.add_argument("--budget", type=float, default=0.01, help="samples as a fraction of the frame")
    ap.add_argument("--repeats", type=int, default=20, help="timed calls per step (p50 / p95 of them)")
    ap.add_argument("--ref-repeats", type=int, default=5, help="reference computations before and after each size")
    ap.add_argument("--threads", type=int, default=2, help="torch / onnxruntime threads")
    ap.add_argument("--backends", default="torch,onnxruntime")
    ap.add_argument("--device", default="auto", help="auto (CPU, and CUDA when there is one), cpu, cuda")
    ap.add_argument("--stream-frames", type=int, default=20, help="frames through Sampler.stream (0: skip)")
    ap.add_argument("--fps", type=float, default=30.0, help="frame rate of the simulated camera of the stream")
    ap.add_argument("--no-full-res", dest="full_res", action="store_false", help="skip the full-resolution RGB2Q row")
    ap.add_argument("--no-twopass", dest="twopass", action="store_false",
                    help="skip the second pass of the learned two-pass kind (twopass)")
    ap.add_argument("--identity-frames", default=None,
                    help="a glob of RGB files (e.g. the kitchen's frame-0007*.color.jpg): check that the fused and "
                         "the plain steps give the same patterns on them at every size")
    ap.add_argument("--qhat-scales", type=float, nargs="*", default=[0.75, 0.5])
    ap.add_argument("--quick", action="store_true", help="5 repeats, 640x480 only, torch only")
    ap.add_argument("--native-frames", type=int, default=0,
                    help="--run with resized frames: test frames at native size to compare on (0 = the run's cap)")
    args = ap.parse_args(argv)
    if args.quick:
        args.repeats, args.sizes, args.backends, args.stream_frames = 5, "640x480", "torch", 5
    return args


def main(argv=None) -> int:
    args = _parse(argv)
    import torch

    torch.set_num_threads(args.threads)
    from qguide.sensor.sampler import Sampler, load_sampler

    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    tmp = tempfile.TemporaryDirectory()
    args.tmp = tmp.name
    if args.untrained and not args.run:
        ck = _untrained_model(Path(tmp.name))
        source = "untrained cpu-size Pix2PixHD + FusionNet, training size 160x120"
        make = lambda **kw: Sampler.from_checkpoints(**ck, verbose=False, **kw)  # noqa: E731
    else:
        source = args.run or args.model
        make = lambda **kw: load_sampler(source, verbose=False, **kw)  # noqa: E731
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"model: {source}; {args.threads} threads; load average {load:.1f}; torch {torch.__version__}; "
          f"{os.cpu_count()} CPUs")
    s0 = make(device="cpu")
    print(f"training size {s0.spec.train_shape}, budget fraction {args.budget:g}, batch 1, "
          f"p50 / p95 of {args.repeats} calls after a warm-up")
    ok = True
    for backend in [b.strip() for b in args.backends.split(",") if b.strip()]:
        for device in _devices(args.device):
            if backend != "torch" and device != "cpu":
                continue  # onnxruntime runs on the CPU here
            for w, h in sizes:
                ok &= _one_size(make, backend, device, w, h, args)
    if args.identity_frames:
        import glob

        files = sorted(glob.glob(args.identity_frames))
        print(f"\nfused vs plain pattern steps on {len(files)} frames of {args.identity_frames}:")
        for w, h, same, n in identity_check(make(device="cpu"), files, sizes, args.budget):
            print(f"  {w}x{h}: identical patterns on {same}/{n} frames")
            ok &= same == n
    if args.run:
        from qguide.sensor.models import comparison_markdown
        from qguide.sensor.simulate import compare_qhat_scales

        print(f"\nQ-hat at reduced resolution on {args.run} (test split), qhat_scale 1 = the run's own patterns:\n")
        print(comparison_markdown(compare_qhat_scales(args.run, args.qhat_scales)))
        native = native_comparison(args.run, args.native_frames)
        if native is not None:
            _print_native(native)
    tmp.cleanup()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
