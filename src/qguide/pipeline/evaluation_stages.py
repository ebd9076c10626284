"""Stages ``evaluate`` (the paper's protocol, Sec. 5) and ``report``.

``evaluate`` feeds every test frame's pattern of every kind to the network trained on that kind
(and, as an extra column, to DepthReconRand), writes the per-frame CSV, Table 1 (JSON and
Markdown) and the figures; the first branch's also draws the Q-map comparison over B, P and M
(:func:`qmap_comparison`, Algorithm 1 on a few figure frames). ``report`` renders the HTML page
from those files, with figures of its own: Q-hat and the importance pattern side by side for
each metric branch, the two passes of each two-pass kind (first pass, its interpolated depth,
the map it gives, the full pattern), and the training curves of every network (each folder's
``log.csv``).
"""

from __future__ import annotations

import numpy as np

from qguide.core.atomic import read_json, write_json_atomic, write_text_atomic
from qguide.evaluate.protocol import combine_tables, evaluate_frame, summarise, table_markdown, write_csv
from qguide.patterns.kinds import KINDS, PatternInputs, build_pattern
from qguide.pipeline.qmap_stage import QMAP_REGION
from qguide.qmaps import sparse_from_mask
from qguide.core.seeding import derive_rng


def included_kinds(ctx) -> list[str]:
    """Kinds in Table 1: every registered kind, less stage-built ones whose stage did not run."""
    out = []
    for name, k in KINDS.items():
        if k.when == "stage" and not ctx.info(name).get("enabled", False):
            continue
        out.append(name)
    return out


def frame_patterns(ctx, kinds, frame, budget: int, n_random: int) -> dict:
    """Every kind's mask(s) for one test frame: ``n_random`` fresh draws of drawn kinds, the
    stored pattern of the others."""
    pats = {}
    for name in kinds:
        k = KINDS[name]
        if k.when == "drawn":
            valid = frame.valid_mask(ctx.dt)
            pats[name] = [build_pattern(name, PatternInputs(frame.shape, rgb=frame.rgb, valid=valid,
                                                            rng=derive_rng(ctx.seed, k.seed_key, frame.name, j)),
                                        budget) for j in range(n_random)]
        else:
            pats[name] = ctx.layout.patterns(name).load_mask("test", frame.name, frame.shape)
    return pats


def stage_evaluate(ctx) -> dict:
    from tqdm.auto import tqdm

    c = ctx.cfg
    test = ctx.split("test")
    budget = ctx.budget()
    kinds = included_kinds(ctx)
    nets: dict[str, object] = {}
    preds = {}
    for k in kinds:  # one predictor object per network: a pattern fed to DepthReconRand is not run twice
        net = ctx.network_kind(k) if ctx.learned else "random"
        if net not in nets:
            nets[net] = ctx.predictor_for(k)
        preds[k] = nets[net]
    rand_pred = preds["random"]
    columns = {}
    if ctx.learned:  # what the learning adds on every row: interpolation from the same samples
        from qguide.predictors import create_predictor

        columns["linear"] = create_predictor("linear")
    rows = []
    R = c.evaluation.random_patterns
    for i in tqdm(range(len(test)), desc="evaluate", disable=not ctx.progress, leave=False):
        f = test[i]
        rows.extend(evaluate_frame(f, preds, frame_patterns(ctx, kinds, f, budget, R), ctx.dt, rand_pred=rand_pred,
                                   columns=columns))
    lay = ctx.layout
    write_csv(lay.per_frame_csv, rows)
    nb, seed = c.evaluation.bootstrap, ctx.seed
    table = summarise(rows, n_boot=nb, seed=seed)
    table_rand = summarise(rows, n_boot=nb, seed=seed, column="rand")
    table["depthreconrand_column"] = {"patterns": table_rand["patterns"], "ci95": table_rand["ci95"],
                                      "relative_to_random": table_rand["relative_to_random"]}
    if columns:
        t = summarise(rows, n_boot=nb, seed=seed, column="linear")
        table["linear_column"] = {"patterns": t["patterns"], "ci95": t["ci95"],
                                  "relative_to_random": t["relative_to_random"]}
    table["budget"] = budget
    table["frame_shape"] = list(test[0].shape)
    table["metric"] = c.sampling.metric
    table["depth_threshold"] = ctx.dt
    prior = f", {c.predictor.prior} prior" if c.predictor.prior != "auto" else ""
    table["predictor"] = c.predictor.name if not ctx.learned else f"{c.predictor.name} ({c.predictor.size} size{prior})"
    table["learned"] = ctx.learned
    table["sampling"] = {k: ctx.sampling_params(k) for k in kinds if KINDS[k].when == "importance"}
    write_json_atomic(lay.table1_json, table)
    md = table_markdown(table)
    md_rand = table_markdown({**table_rand, "win_rate": {}, "metric": c.sampling.metric})
    write_text_atomic(lay.table1_md, md + "\nAll patterns fed to DepthReconRand:\n\n" + md_rand)
    _figures(ctx, rows, kinds, preds, test, budget)
    return {"frames": len(test), "table": table["patterns"]}


def figure_frames(n_test: int, n: int, most: int = 3) -> list[int]:
    """Indices of the test frames shown in the figures: ``min(n, most, n_test)`` spread evenly."""
    k = min(int(n), int(most), int(n_test))
    if k <= 0:
        return []
    return [int(i) for i in np.linspace(0, n_test - 1, k).round().astype(int)]


def _figures(ctx, rows, kinds, preds, test, budget) -> list[str]:
    from qguide.evaluate.figures import FramePanel, q_figure, qualitative_figure, scatter_figure, sigma_figure
    from qguide.metrics import evaluate as evaluate_metric

    lay = ctx.layout
    c = ctx.cfg
    metric = c.sampling.metric
    made = ["scatter"]
    scatter_figure(rows, lay.figure("scatter"), [k for k in kinds if k != "random_valid"])
    idx = figure_frames(len(test), c.evaluation.figures)
    if idx:
        shown = [k for k in kinds if k != "random_valid"]
        panels = []
        for i in idx:
            f = test[i]
            pats = frame_patterns(ctx, shown, f, budget, 1)
            pan = FramePanel(f)
            for k in shown:
                m = pats[k][0] if isinstance(pats[k], list) else pats[k]
                y = preds[k].predict(f.rgb[None], sparse_from_mask(f.depth, m, ctx.dt)[None])[0]
                pan.masks[k], pan.predictions[k] = m, y
                pan.errors[k] = evaluate_metric(metric, f.depth, y, ctx.dt)
            panels.append(pan)
        qualitative_figure(panels, lay.figure("qualitative"), metric=metric)
        q_figure([(test[i], lay.qmaps().load("test", test[i].name, test[i].shape),
                   lay.qhats().load("test", test[i].name, test[i].shape)) for i in idx], lay.figure("q"),
                 metric=metric, dt=ctx.dt)
        made += ["qualitative", "q"]
        if ctx.stage.branch is None:  # the first branch's DepthReconRand; the others would repeat it
            _qmap_comparison(ctx, [test[i] for i in idx[:QMAP_FIGURE_FRAMES]], preds["random"], budget)
            made.append(QMAP_FIGURE)
    p_sweep = "DepthReconRand" if ctx.learned else predictor_label(False, c.predictor.name)
    if sigma_figure(read_json(lay.sigma_file), lay.figure("sigma"), predictor=p_sweep):
        made.append("sigma")
    return made


#: file stem (``evaluate/fig_<stem>.png``) and sidecar of the Q-map comparison over B, P and M
QMAP_FIGURE = "qmaps_bpm"
#: test frames of the Q-map comparison (each costs len(P) x len(B) x len(M) Q maps of J patterns)
QMAP_FIGURE_FRAMES = 2


def qmap_figure_metrics(run_metric: str) -> list[str]:
    """Error measures of the Q-map comparison: every Table 1 column (the paper's RMSE, REL and MAD,
    and every metric registered since, :func:`qguide.metrics.table_metrics`), plus the run's own M
    if it is another."""
    from qguide.metrics import table_metrics

    return list(dict.fromkeys([*table_metrics(), run_metric]))


def predictor_label(learned: bool, name: str) -> str:
    """How figures and the report name the P that made the Q maps and reconstructed the patterns:
    ``DepthReconRand (fusionnet)`` for a trained network, ``linear interpolation`` for the
    untrained ``linear``, the predictor's name otherwise."""
    if learned:
        return f"DepthReconRand ({name})"
    return "linear interpolation" if name == "linear" else name


def comparison_budgets(budget: int) -> list[int]:
    """B and B/10 (the paper's 9728 and 973), rounded, at least 1, without repeats."""
    return list(dict.fromkeys([int(budget), max(1, int(round(budget / 10)))]))


def qmap_of(predictor, frame, budget: int, J: int, metric: str, dt: float, seed: int, region: str):
    """The Q map of ``frame`` as stage ``qmaps`` computes it (Algorithm 1 seeded by the run seed
    and the frame name): on the device of a network predictor, on the host otherwise."""
    from qguide.qmaps import compute_qmap, compute_qmap_device
    from qguide.core.seeding import derive_seed

    if callable(getattr(predictor, "predict_tensor", None)) and getattr(predictor, "device", None) is not None:
        return compute_qmap_device(predictor, frame.rgb, frame.depth, budget, J, metric, dt,
                                   seed=derive_seed(seed, "qmap", frame.name), batch_size=predictor.batch_size,
                                   region=region)
    return compute_qmap(predictor, frame.rgb, frame.depth, budget, J, metric, dt,
                        rng=derive_rng(seed, "qmap", frame.name), region=region)


def qmap_comparison(frames, predictors: dict, budgets, metrics, J: int, dt: float, seed: int, region: str):
    """True Q maps of ``frames`` for every predictor, budget and error measure (the paper's
    comparison over B, P and M).

    Parameters
    ----------
    frames : sequence of qguide.data.Frame
    predictors : dict
        Label -> predictor (a trained network or interpolation).
    budgets, metrics : sequence
        B values and registered metric names.
    J, dt, seed, region :
        Algorithm 1's patterns per map, DT, the run seed and the sampling region.

    Returns
    -------
    qguide.evaluate.figures.QMapComparison
        With one map per (frame, predictor, budget, metric). At one budget every predictor and
        metric sees the same J patterns; the cell of the run's P, B and M is the map of stage
        ``qmaps``.
    """
    from qguide.evaluate.figures import QMapComparison

    maps = {}
    for f in frames:
        for label, pred in predictors.items():
            for b in budgets:
                for m in metrics:
                    maps[(f.name, label, int(b), m)] = qmap_of(pred, f, int(b), J, m, dt, seed, region)
    return QMapComparison(list(frames), list(predictors), [int(b) for b in budgets], list(metrics), maps, int(J),
                          float(dt))


def _qmap_comparison(ctx, frames, run_predictor, budget: int) -> None:
    from qguide.evaluate.figures import qmap_comparison_figure
    from qguide.predictors import create_predictor

    c = ctx.cfg
    own = predictor_label(ctx.learned, c.predictor.name)
    predictors = {own: run_predictor}
    if c.predictor.name != "linear":
        predictors[predictor_label(False, "linear")] = create_predictor("linear")
    metrics = qmap_figure_metrics(c.sampling.metric)
    budgets = comparison_budgets(budget)
    cmp = qmap_comparison(frames, predictors, budgets, metrics, c.sampling.J, ctx.dt, ctx.seed, QMAP_REGION)
    qmap_comparison_figure(cmp, ctx.layout.figure(QMAP_FIGURE))
    h, w = frames[0].shape
    write_json_atomic(ctx.layout.evaluate_dir / f"{QMAP_FIGURE}.json",
                      {"frames": [f.name for f in frames], "frame_shape": [h, w], "J": int(c.sampling.J),
                       "budgets": budgets, "predictors": list(predictors), "trained": [own] if ctx.learned else [],
                       "metrics": metrics, "region": QMAP_REGION, "run_metric": c.sampling.metric})


def stage_table1(ctx) -> dict:
    """Table 1 as the paper made it: RMSE from the M = RMSE branch, REL from the M = REL branch
    (each branch with its own Q maps, RGB2Q, sigma and networks); a column without a branch of
    its own comes from the first branch (``sampling.metric``)."""
    primary = ctx.cfg.sampling.metric
    branches = list(dict.fromkeys([primary, *ctx.cfg.evaluation.metrics]))
    tables = {b: read_json(ctx.run.layout_for(None if b == primary else b).table1_json) for b in branches}
    table = combine_tables(tables, primary)
    write_json_atomic(ctx.out / "table1.json", table)
    write_text_atomic(ctx.out / "table1.md", table_markdown(table))
    return {"columns": table["columns"]}


#: file stems of the report stage's own figures (``report/fig_<stem>.png``)
METRICS_FIGURE, TRAINING_FIGURE, TWO_PASS_FIGURE = "metrics", "training", "twopass"


def report_figure(layout, name: str):
    """Path of a figure the report stage draws: ``report/fig_<name>.png``."""
    return layout.report_dir / f"fig_{name}.png"


def _metric_comparison(ctx, table: dict):
    """Q-hat and the importance pattern of each metric branch for the figure frames (the paper's
    RMSE vs REL comparison); None without a second branch or without figure frames."""
    from qguide.evaluate.figures import BranchView, metric_comparison_figure
    from qguide.evaluate.report import metric_comparison_caption

    c = ctx.cfg
    branches = list(dict.fromkeys([c.sampling.metric, *c.evaluation.metrics]))
    test = ctx.split("test")
    idx = figure_frames(len(test), c.evaluation.figures)
    if len(branches) < 2 or not idx:
        return None
    lays = {b: ctx.run.layout_for(None if b == c.sampling.metric else b) for b in branches}
    sig = {b: read_json(lay.sigma_file).get("importance", {}) for b, lay in lays.items()}
    items = []
    for i in idx:
        f = test[i]
        items.append((f, [BranchView(b, lays[b].qhats().load("test", f.name, f.shape),
                                     lays[b].patterns("importance").load_mask("test", f.name, f.shape),
                                     sig[b].get("sigma"), sig[b].get("smoothing")) for b in branches]))
    path = report_figure(ctx.layout, METRICS_FIGURE)
    metric_comparison_figure(items, path)
    return (path, "Q-hat and importance patterns per error measure M",
            metric_comparison_caption(branches, [f.name for f, _ in items], table["budget"], sig))


def _two_pass_views(ctx, table: dict):
    """The two passes of every two-pass kind in Table 1 for the figure frames (first pass, its
    interpolated depth, the map it gives, the full pattern); None without such a kind or frame."""
    from qguide.evaluate.figures import TwoPassView
    from qguide.patterns.importance import smooth_map
    from qguide.patterns.twopass import first_pass
    from qguide.patterns.kinds import map_kind
    from qguide.pipeline.sampling_stages import first_pass_map

    kinds = [k for k in KINDS if k in table["patterns"] and KINDS[k].two_pass]  # registration order
    test = ctx.split("test")
    idx = figure_frames(len(test), ctx.cfg.evaluation.figures, most=2)
    if not kinds or not idx:
        return None
    budget, dt = int(table["budget"]), float(table["depth_threshold"])
    translators = {k: _translator_of(ctx, k) for k in kinds}
    kinds = [k for k in kinds if k in table.get("sampling", {}) and (translators[k] is not None
                                                                      or not KINDS[k].learned_map)]
    if not kinds:
        return None
    items = []
    for i in idx:
        f, views = test[i], []
        for k in kinds:
            s = table["sampling"][k]
            first = first_pass(f.shape, budget, float(s["grid_fraction"]))
            mk = map_kind(k, s)  # a learned kind that kept its rule's map samples the rule's
            qmap = first_pass_map(mk, f, budget, float(s["grid_fraction"]), dt, translators[k] if mk == k else None)
            if float(s["smoothing"]) > 0:
                qmap = smooth_map(qmap, float(s["smoothing"]))
            views.append(TwoPassView(k, first, sparse_from_mask(f.depth, first, dt), qmap,
                                     ctx.layout.patterns(k).load_mask("test", f.name, f.shape),
                                     float(s["grid_fraction"]), float(s["sigma"])))
        items.append((f, views))
    return items


def _translator_of(ctx, kind: str):
    """The trained translator a learned two-pass kind's map needs (this branch's), None otherwise
    or when the run has none (a kind unregistered since, a stage skipped)."""
    t = KINDS[kind].translator
    if t is None:
        return None
    path = ctx.layout.stage_dir(t) / "best.safetensors"
    if not path.is_file():
        return None
    from qguide.rgb2q.rgbd2q import load_rgbd2q

    return load_rgbd2q(path, device="cpu")  # two figure frames; the report reads no device setting


def _two_pass_figure(ctx, table: dict):
    """``(path, alt, caption)`` of the two-pass figure, or None (no two-pass kind in the run)."""
    from qguide.evaluate.figures import two_pass_figure
    from qguide.evaluate.report import two_pass_caption

    items = _two_pass_views(ctx, table)
    if items is None:
        return None
    path = report_figure(ctx.layout, TWO_PASS_FIGURE)
    two_pass_figure(items, path)
    kinds = [v.kind for v in items[0][1]]
    return path, "The two passes of a two-pass pattern", two_pass_caption(kinds, [f.name for f, _ in items],
                                                                           table["budget"], table["depth_threshold"])


def training_curves(run) -> list:
    """Every training folder's ``log.csv`` in the run (stage folders and their subfolders, e.g.
    the Gofer members) as :class:`qguide.evaluate.figures.TrainingCurve`, in stage order."""
    from qguide.evaluate.figures import TrainingCurve

    out = []
    for st in run.stages:
        folder = run.dir(st.name)
        if not folder.is_dir():
            continue
        logs = [folder / "log.csv", *sorted(folder.glob("*/log.csv")), *sorted(folder.glob("*/*/log.csv"))]
        base = st.name.partition("@")[0]
        family = {"rgb2q": "RGB2Q translator (Step 3)",
                  "rgbd2q": "two-pass translator (rgbd2q)"}.get(base, "depth-completion networks")
        for log in logs:
            if not log.is_file():
                continue
            sub = log.parent.relative_to(folder).as_posix()
            label = st.name if sub == "." else f"{st.name}/{sub}"
            curve = TrainingCurve.from_csv(log.read_text(encoding="utf-8"), label, family)
            if curve is not None:
                out.append(curve)
    return out


def stage_report(ctx) -> dict:
    """The HTML report, plus copies of it and of Table 1 at the top of the run folder."""
    from qguide.core.config import to_toml
    from qguide.evaluate.figures import training_figure
    from qguide.evaluate.report import ReportInputs, paper_differences, training_caption, write_report

    lay = ctx.layout
    table = read_json(lay.stage_dir("table1") / "table1.json")
    gofer = dict(ctx.info("gofer"))
    if gofer.get("enabled"):
        from qguide.pipeline.gofer_stage import GOFER_K, GOFER_SELECTION

        gofer.update({"K": GOFER_K, "selection": GOFER_SELECTION})
    stages = [(name, "done" if name == "report" else state, el) for name, state, el in ctx.run.status()]
    info = ctx.info("data")
    data = info.get("description") or info.get("root", "")
    counts = info.get("counts", {})
    subtitle = f"data: {data} ({', '.join(f'{k} {v}' for k, v in counts.items())} frames)" if counts else ""
    figures = []
    cmp = _metric_comparison(ctx, table)
    if cmp is not None:
        figures.append(cmp)
    two = _two_pass_figure(ctx, table)
    if two is not None:
        figures.append(two)
    curves = training_curves(ctx.run)
    if training_figure(curves, report_figure(lay, TRAINING_FIGURE)):
        figures.append((report_figure(lay, TRAINING_FIGURE), "Training curves", training_caption(curves)))
    inp = ReportInputs(title=ctx.cfg.run.name, table=table, layout=lay, stages=stages, skipped=ctx.run.skipped(),
                       config_toml=to_toml(ctx.run.cfg), random_patterns=ctx.cfg.evaluation.random_patterns,
                       gofer=gofer, subtitle=subtitle, figures=figures, differences=paper_differences(ctx.run.cfg))
    path = write_report(lay.report_html, inp)
    write_json_atomic(lay.report_dir / "table1.json", table)
    # convenience copies where users look first (not part of any stage's record)
    write_text_atomic(ctx.run.rundir / "report.html", path.read_text(encoding="utf-8"))
    write_json_atomic(ctx.run.rundir / "table1.json", table)
    return {"report": str(path)}
