"""The stage table of the paper's method, derived from the pattern-kind registry.

========================  ===============================================================
``data``                  the dataset in the reference layout (synthesised or imported)
``check``                 every frame read once; bad frames fail the run or are skipped
``recon_random``          Step 1: train DepthReconRand on uniformly random patterns
``qmaps``                 Step 2: true Q maps on every split (Algorithm 1)
``rgb2q``                 Step 3: train RGB2Q on (RGB, Q) pairs of the training split
``qhat``                  Step 3: predict Q-hat for every split
``patterns_fixed``        patterns built from the frame alone (grid, SLIC superpixels, ...)
``sigma``                 choose sigma (and blur) of Gaussian sampling on the validation split
``patterns_importance``   Step 4: importance (Q-hat) and oracle (Q) patterns, coarse grid
``rgbd2q``                train the two-pass translator (kind ``twopass``) after ``qmaps``
``sigma_rgbd2q``          sigma, blur and first-pass share of ``twopass`` on validation, and whether
                          its learned map beats the rule's (else it keeps the rule's)
``patterns_rgbd2q``       ``twopass`` patterns: a first pass, then its learned map's
``recon_<kind>``          a network per stored kind: DepthReconGrid, DepthReconSP,
                          DepthReconQ (``recon_importance``, Step 5), the oracle's
``gofer``                 Gofer et al. 2021: ensemble, closed-loop patterns, final network
``evaluate``              the paper's protocol (Sec. 5): Table 1, per-frame CSV, figures
``<stage>@<m>``           the stages that depend on M again for each further metric m of
                          ``evaluation.metrics`` (folder ``M_<m>/<stage>``)
``table1``                Table 1 as the paper made it: each column from the branch of its M
``report``                the self-contained HTML report
========================  ===============================================================

Each stage lists the configuration keys it reads; its fingerprint is derived from them
(:mod:`qguide.pipeline.engine`) and from its salt: the pattern kinds it builds, and for
``evaluate`` (and so ``table1``) and ``report`` the Table 1 column metrics
(:func:`qguide.metrics.columns_salt`), so a newly registered metric reruns the evaluation and
what follows it, not the training.
"""

from __future__ import annotations

import dataclasses
import functools

from qguide.metrics import columns_salt
from qguide.patterns.kinds import KINDS
from qguide.pipeline.data_stages import stage_check, stage_data
from qguide.pipeline.engine import Stage
from qguide.pipeline.evaluation_stages import stage_evaluate, stage_report, stage_table1
from qguide.pipeline.gofer_stage import GOFER_READS, stage_gofer
from qguide.pipeline.qmap_stage import stage_qmaps
from qguide.pipeline.recon_stages import make_recon_body, recon_reads
from qguide.pipeline.rgb2q_stages import RGB2Q_KEYS, RGBD2Q_KEYS, stage_qhat, stage_rgb2q, stage_rgbd2q
from qguide.pipeline.sampling_stages import (
    importance_kinds,
    stage_patterns_fixed,
    stage_patterns_importance,
    stage_patterns_learned,
    stage_sigma,
    stage_sigma_learned,
    translator_stages,
)

_NETWORK_DOCS = {"random": "Step 1: DepthReconRand", "grid": "DepthReconGrid (baseline network)",
                 "superpixel": "DepthReconSP (baseline network)", "importance": "Step 5: DepthReconQ",
                 "oracle": "oracle network (predictor.train_oracle)"}
#: what predictor_for / inference_batch read: every stage that runs a trained network declares them
INFERENCE_KEYS = ("predictor.name", "predictor.size", "predictor.prior", "predictor.qmap_batch", "run.device",
                  "sampling.J")
SAMPLE_KEYS = ("sampling.budget", "sampling.depth_threshold", "sampling.metric", "run.seed")

#: what the sigma stages read besides SAMPLE_KEYS and INFERENCE_KEYS
SIGMA_KEYS = ("sampling.sigma", "sampling.grid_fraction", "sampling.smoothing", "sampling.search", "sampling.border")
#: what the stages building importance patterns read
PATTERN_KEYS = ("sampling.grid_fraction", "sampling.border", "sampling.budget", "sampling.depth_threshold")


#: what of a Table 1 metric shapes the evaluate stage's files (tables, CSV, figures) besides its name
DISPLAY_FIELDS = ("header", "fmt", "relative", "unit", "q_term", "q_unit")

#: stages with one instance per metric branch: everything whose result depends on M
BRANCHED = ("recon_random", "qmaps", "rgb2q", "qhat", "sigma", "patterns_importance", "evaluate")


def build_stages(cfg=None) -> tuple[Stage, ...]:
    """The pipeline's stages in execution order, for the pattern kinds registered now and the
    metric branches of ``cfg`` (``evaluation.metrics``; none without ``cfg``)."""
    base = _base_stages()
    extra = [m for m in (cfg.branches[1:] if cfg is not None else [])]
    if not extra:
        return base
    branched = set(BRANCHED) | {s.name for s in base if s.name.startswith("recon_")} | set(learned_stages())
    out = []
    for st in base:
        if st.name in ("table1", "report"):
            continue
        out.append(st)
        if st.name == "evaluate":  # then every branch's stages, in the same order
            for m in extra:
                for b in base:
                    if b.name in branched:
                        out.append(_branch(b, m, branched, warm_start(cfg, b.name, m), cfg))
    t1 = next(s for s in base if s.name == "table1")
    out.append(dataclasses.replace(t1, deps=t1.deps + tuple(f"evaluate@{m}" for m in extra)))
    out.append(next(s for s in base if s.name == "report"))
    return tuple(out)


def learned_stages() -> list[str]:
    """The stages of the kinds whose map needs a translator (``rgbd2q``, ``sigma_rgbd2q``,
    ``patterns_rgbd2q``), each with one instance per metric branch like ``rgb2q``."""
    return [f"{p}{t}" for t in translator_stages() for p in ("", "sigma_", "patterns_")]


def warm_start(cfg, stage: str, metric: str) -> bool:
    """Whether stage ``stage`` of metric branch ``metric`` is a network started from the first
    branch's ``stage``: a depth-completion network of a kind whose patterns are the same in every
    branch (``train.recon_branch.warm_start``), or a translator (``rgb2q``, ``rgbd2q``) with
    ``train.rgb2q_branch.warm_start`` (its target the branch's own Q, its start the first
    branch's translator, its recipe ``train.<stage>_branch``)."""
    from qguide.pipeline.recon_stages import branch_start, same_patterns_in_every_branch
    from qguide.pipeline.rgb2q_stages import translator_branch_start

    if stage.startswith("recon_"):
        return branch_start(cfg, metric) and same_patterns_in_every_branch(stage[len("recon_"):])
    return stage in ("rgb2q", *translator_stages()) and translator_branch_start(cfg, stage, metric)


def _branch(st: Stage, metric: str, branched: set[str], warm: bool = False, cfg=None) -> Stage:
    deps = tuple(f"{d}@{metric}" if d in branched else d for d in st.deps)
    reads = st.reads + ("sampling.metric",)
    if st.name.startswith("recon_"):  # the branch's recipe (warm start or not) instead of the first's
        reads = recon_reads(st.name[len("recon_"):], metric, cfg) + ("sampling.metric",)
        if warm:  # started from the first branch's network of the same kind
            deps += (st.name,)
    elif warm:  # a translator started from the first branch's, with the branch recipe
        from qguide.pipeline.rgb2q_stages import TRANSLATOR_WARM_START_KEY

        reads += (f"train.{st.name}_branch", TRANSLATOR_WARM_START_KEY)
        deps += (st.name,)
    return dataclasses.replace(st, name=f"{st.name}@{metric}", deps=deps,
                               doc=f"{st.doc} [M = {metric}]" + (" (from the first branch's)" if warm else ""),
                               branch=metric, reads=tuple(dict.fromkeys(reads)),
                               overrides=(("sampling.metric", metric),))


def _base_stages() -> tuple[Stage, ...]:
    fixed = tuple(n for n, k in KINDS.items() if k.when == "fixed")
    importance = tuple(importance_kinds())  # those whose map needs no translator
    stage_kinds = tuple(n for n, k in KINDS.items() if k.when == "stage")
    trained = tuple(n for n, k in KINDS.items() if k.trains_own and k.when in ("fixed", "importance"))
    switches = tuple(dict.fromkeys(k.trained_if for k in KINDS.values() if k.trained_if))
    st = [
        Stage("data", (), ("data.sources", "data.resize", "run.seed", "run.workers"),
              stage_data, "dataset in the reference layout", main_only=True),
        Stage("check", ("data",), ("data.on_bad_frame", "sampling.depth_threshold", "sampling.budget",
                                   "run.workers"), stage_check, "check every frame", main_only=True),
        Stage("recon_random", ("check",), recon_reads("random"), make_recon_body("random"), _NETWORK_DOCS["random"]),
        Stage("qmaps", ("recon_random",), ("sampling.J", "run.workers")
              + SAMPLE_KEYS + INFERENCE_KEYS, stage_qmaps, "Step 2: true Q maps", per_frame=True),
        Stage("rgb2q", ("qmaps",), RGB2Q_KEYS + ("sampling.depth_threshold", "run.seed", "run.device"),
              stage_rgb2q, "Step 3: train RGB2Q"),
        Stage("qhat", ("rgb2q",), ("run.device", "sampling.depth_threshold"), stage_qhat, "Step 3: predict Q-hat",
              per_frame=True),
        Stage("patterns_fixed", ("check",), ("sampling.budget", "run.seed", "run.workers"),
              stage_patterns_fixed, " + ".join(fixed) + " patterns", salt=fixed, per_frame=True),
        Stage("sigma", ("qhat", "recon_random"), SIGMA_KEYS + SAMPLE_KEYS + INFERENCE_KEYS, stage_sigma, "choose sigma, blur and grid share on validation",
              main_only=True, salt=importance),
        Stage("patterns_importance", ("sigma", "qmaps"), PATTERN_KEYS, stage_patterns_importance, "Step 4: Gaussian sampling + coarse grid", salt=importance, per_frame=True),
    ]
    st += _learned_map_stages()
    for kind in trained:
        src = "patterns_fixed" if KINDS[kind].when == "fixed" else "patterns_importance"
        if KINDS[kind].learned_map:
            src = f"patterns_{KINDS[kind].translator}"
        st.append(Stage(f"recon_{kind}", (src, "recon_random"), recon_reads(kind), make_recon_body(kind),
                        _NETWORK_DOCS.get(kind, f"network trained on {kind} patterns")))
    for kind in stage_kinds:
        if kind == "gofer":
            st.append(Stage("gofer", ("recon_random",), GOFER_READS, stage_gofer,
                            "Gofer et al. 2021: ensemble, patterns, final network"))
    networks = tuple(s.name for s in st if s.name.startswith("recon_") and s.name != "recon_random")
    learned = tuple(f"patterns_{t}" for t in translator_stages())
    st.append(Stage("evaluate", networks + ("patterns_fixed", "patterns_importance") + learned + stage_kinds,
                    ("evaluation.random_patterns", "evaluation.bootstrap", "evaluation.figures")
                    + switches
                    + SAMPLE_KEYS + INFERENCE_KEYS,
                    stage_evaluate, "paper's protocol: Table 1", main_only=True,
                    salt=(*KINDS, columns_salt(*DISPLAY_FIELDS))))
    st.append(Stage("table1", ("evaluate",), ("sampling.metric", "evaluation.metrics"), stage_table1,
                    "Table 1: each column from the branch of its metric", main_only=True))
    st.append(Stage("report", ("table1",), ("run.name", "evaluation.random_patterns", "gofer.enabled",
                                           "sampling.metric", "evaluation.metrics", "evaluation.figures"),
                    stage_report, "HTML report", main_only=True, salt=columns_salt("caption")))
    return tuple(st)


def _learned_map_stages() -> list[Stage]:
    """Per translator ``t`` that an importance kind's map needs: ``t`` (train it, after the Q
    maps), ``sigma_t`` and ``patterns_t`` (as ``sigma`` and ``patterns_importance``, for its kinds
    only, so that the other kinds' stages and fingerprints do not depend on it)."""
    out = []
    for t in translator_stages():
        kinds = tuple(importance_kinds(t))
        out += [
            Stage(t, ("qmaps", "rgb2q"), RGBD2Q_KEYS, stage_rgbd2q, f"train the two-pass translator {t}, guided by RGB2Q"),
            # after ``sigma``: a learned map is kept only where it beats its rule at the rule's chosen sampling
            Stage(f"sigma_{t}", (t, "recon_random", "sigma"), SIGMA_KEYS + SAMPLE_KEYS + INFERENCE_KEYS,
                  functools.partial(stage_sigma_learned, translator=t),
                  f"choose sigma, blur and first-pass share of {' + '.join(kinds)} on validation, "
                  "and whether the learned map beats the rule's",
                  main_only=True, salt=kinds),
            Stage(f"patterns_{t}", (f"sigma_{t}", t), PATTERN_KEYS + ("run.device",),
                  functools.partial(stage_patterns_learned, translator=t),
                  f"two passes: {' + '.join(kinds)} patterns", salt=kinds, per_frame=True),
        ]
    return out
