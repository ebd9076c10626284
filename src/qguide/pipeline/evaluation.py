"""Stages ``evaluate`` (the paper's protocol, Sec. 5) and ``report``.

``evaluate`` feeds every test frame's pattern of every kind to the network trained on that kind
(and, as an extra column, to DepthReconRand), writes the per-frame CSV, Table 1 (JSON and
Markdown) and the figures. ``report`` renders the HTML page from those files.
"""

from __future__ import annotations

import numpy as np

from qguide._io import read_json, write_json_atomic, write_text_atomic
from qguide.evaluate import combine_tables, evaluate_frame, summarise, table_markdown, write_csv
from qguide.patterns.kinds import KINDS, PatternInputs, build_pattern
from qguide.qmaps import sparse_from_mask
from qguide.seeding import derive_rng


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
    table["predictor"] = c.predictor.name if not ctx.learned else f"{c.predictor.name} ({c.predictor.size} size)"
    table["learned"] = ctx.learned
    table["sampling"] = {k: ctx.sampling_params(k) for k in kinds if KINDS[k].when == "importance"}
    write_json_atomic(lay.table1_json, table)
    md = table_markdown(table)
    md_rand = table_markdown({**table_rand, "win_rate": {}, "metric": c.sampling.metric})
    write_text_atomic(lay.table1_md, md + "\nAll patterns fed to DepthReconRand:\n\n" + md_rand)
    _figures(ctx, rows, kinds, preds, test, budget)
    return {"frames": len(test), "table": table["patterns"]}


def _figures(ctx, rows, kinds, preds, test, budget) -> list[str]:
    from qguide.figures import FramePanel, q_figure, qualitative_figure, scatter_figure, sigma_figure
    from qguide.metrics import evaluate as evaluate_metric

    lay = ctx.layout
    n = int(ctx.cfg.evaluation.figures)
    made = ["scatter"]
    scatter_figure(rows, lay.figure("scatter"), [k for k in kinds if k != "random_valid"])
    if n > 0:
        idx = np.linspace(0, len(test) - 1, min(n, 3, len(test))).round().astype(int)
        shown = [k for k in kinds if k != "random_valid"]
        panels = []
        for i in idx:
            f = test[int(i)]
            pats = frame_patterns(ctx, shown, f, budget, 1)
            pan = FramePanel(f)
            for k in shown:
                m = pats[k][0] if isinstance(pats[k], list) else pats[k]
                y = preds[k].predict(f.rgb[None], sparse_from_mask(f.depth, m, ctx.dt)[None])[0]
                pan.masks[k], pan.predictions[k] = m, y
                pan.errors[k] = evaluate_metric("rmse", f.depth, y, ctx.dt)
            panels.append(pan)
        qualitative_figure(panels, lay.figure("qualitative"))
        q_figure([(test[int(i)], lay.qmaps().load("test", test[int(i)].name, test[int(i)].shape),
                   lay.qhats().load("test", test[int(i)].name, test[int(i)].shape)) for i in idx], lay.figure("q"))
        made += ["qualitative", "q"]
    if sigma_figure(read_json(lay.sigma_file), lay.figure("sigma")):
        made.append("sigma")
    return made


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


def stage_report(ctx) -> dict:
    """The HTML report, plus copies of it and of Table 1 at the top of the run folder."""
    from qguide.config import to_toml
    from qguide.report import ReportInputs, write_report

    lay = ctx.layout
    table = read_json(lay.stage_dir("table1") / "table1.json")
    gofer = dict(ctx.info("gofer"))
    if gofer.get("enabled"):
        gofer.update({"K": ctx.cfg.gofer.K, "selection": ctx.cfg.gofer.selection})
    stages = [(name, "done" if name == "report" else state, el) for name, state, el in ctx.run.status()]
    info = ctx.info("data")
    data = info.get("description") or info.get("root", "")
    counts = info.get("counts", {})
    subtitle = f"data: {data} ({', '.join(f'{k} {v}' for k, v in counts.items())} frames)" if counts else ""
    inp = ReportInputs(title=ctx.cfg.run.name, table=table, layout=lay, stages=stages, skipped=ctx.run.skipped(),
                       config_toml=to_toml(ctx.run.cfg), random_patterns=ctx.cfg.evaluation.random_patterns,
                       gofer=gofer, subtitle=subtitle)
    path = write_report(lay.report_html, inp)
    write_json_atomic(lay.report_dir / "table1.json", table)
    # convenience copies where users look first (not part of any stage's record)
    write_text_atomic(ctx.run.rundir / "report.html", path.read_text(encoding="utf-8"))
    write_json_atomic(ctx.run.rundir / "table1.json", table)
    return {"report": str(path)}
