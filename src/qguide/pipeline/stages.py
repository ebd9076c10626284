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
``recon_<kind>``          a network per stored kind: DepthReconGrid, DepthReconSP,
                          DepthReconQ (``recon_importance``, Step 5), the oracle's
``gofer``                 Gofer et al. 2021: ensemble, closed-loop patterns, final network
``evaluate``              the paper's protocol (Sec. 5): Table 1, per-frame CSV, figures
``report``                the self-contained HTML report
========================  ===============================================================

Each stage lists the configuration keys it reads; its fingerprint is derived from them
(:mod:`qguide.pipeline.engine`).
"""

from __future__ import annotations

from qguide.patterns.kinds import KINDS
from qguide.pipeline.data import stage_check, stage_data
from qguide.pipeline.engine import Stage
from qguide.pipeline.evaluation import stage_evaluate, stage_report
from qguide.pipeline.gofer import GOFER_READS, stage_gofer
from qguide.pipeline.qmaps import stage_qmaps
from qguide.pipeline.recon import make_recon_body, recon_reads
from qguide.pipeline.rgb2q import RGB2Q_KEYS, stage_qhat, stage_rgb2q
from qguide.pipeline.sampling import stage_patterns_fixed, stage_patterns_importance, stage_sigma

_NETWORK_DOCS = {"random": "Step 1: DepthReconRand", "grid": "DepthReconGrid (baseline network)",
                 "superpixel": "DepthReconSP (baseline network)", "importance": "Step 5: DepthReconQ",
                 "oracle": "oracle network (predictor.train_oracle)"}
#: what predictor_for / inference_batch read: every stage that runs a trained network declares them
INFERENCE_KEYS = ("predictor.name", "predictor.size", "predictor.qmap_batch", "run.device", "sampling.J")
SAMPLE_KEYS = ("sampling.budget", "sampling.depth_threshold", "sampling.metric", "run.seed")


def build_stages() -> tuple[Stage, ...]:
    """The pipeline's stages in execution order, for the pattern kinds registered now."""
    fixed = tuple(n for n, k in KINDS.items() if k.when == "fixed")
    importance = tuple(n for n, k in KINDS.items() if k.when == "importance")
    stage_kinds = tuple(n for n, k in KINDS.items() if k.when == "stage")
    trained = tuple(n for n, k in KINDS.items() if k.trains_own and k.when in ("fixed", "importance"))
    switches = tuple(dict.fromkeys(k.trained_if for k in KINDS.values() if k.trained_if))
    st = [
        Stage("data", (), ("data.source", "data.root", "data.depth_scale", "data.frames", "data.width",
                           "data.height", "data.resize", "data.max_frames", "run.seed", "run.workers"),
              stage_data, "dataset in the reference layout", main_only=True),
        Stage("check", ("data",), ("data.on_bad_frame", "sampling.depth_threshold", "sampling.budget",
                                   "run.workers"), stage_check, "check every frame", main_only=True),
        Stage("recon_random", ("check",), recon_reads("random"), make_recon_body("random"), _NETWORK_DOCS["random"]),
        Stage("qmaps", ("recon_random",), ("sampling.J", "sampling.qmap_region", "run.workers")
              + SAMPLE_KEYS + INFERENCE_KEYS, stage_qmaps, "Step 2: true Q maps", per_frame=True),
        Stage("rgb2q", ("qmaps",), RGB2Q_KEYS + ("sampling.depth_threshold", "run.seed", "run.device"),
              stage_rgb2q, "Step 3: train RGB2Q"),
        Stage("qhat", ("rgb2q",), ("run.device", "sampling.depth_threshold"), stage_qhat, "Step 3: predict Q-hat",
              per_frame=True),
        Stage("patterns_fixed", ("check",), ("sampling.budget", "sampling.compactness", "run.seed", "run.workers"),
              stage_patterns_fixed, " + ".join(fixed) + " patterns", salt=fixed, per_frame=True),
        Stage("sigma", ("qhat", "recon_random"), ("sampling.sigma", "sampling.sigma_grid", "sampling.grid_fraction",
                                                  "sampling.border", "sampling.smoothing", "sampling.smoothing_grid")
              + SAMPLE_KEYS + INFERENCE_KEYS, stage_sigma, "choose sigma (and blur) on validation",
              main_only=True, salt=importance),
        Stage("patterns_importance", ("sigma", "qmaps"), ("sampling.grid_fraction", "sampling.border",
                                                          "sampling.budget"),
              stage_patterns_importance, "Step 4: Gaussian sampling + coarse grid", salt=importance, per_frame=True),
    ]
    for kind in trained:
        src = "patterns_fixed" if KINDS[kind].when == "fixed" else "patterns_importance"
        st.append(Stage(f"recon_{kind}", (src, "recon_random"), recon_reads(kind), make_recon_body(kind),
                        _NETWORK_DOCS.get(kind, f"network trained on {kind} patterns")))
    for kind in stage_kinds:
        if kind == "gofer":
            st.append(Stage("gofer", ("recon_random",), GOFER_READS, stage_gofer,
                            "Gofer et al. 2021: ensemble, patterns, final network"))
    networks = tuple(s.name for s in st if s.name.startswith("recon_") and s.name != "recon_random")
    st.append(Stage("evaluate", networks + ("patterns_fixed", "patterns_importance") + stage_kinds,
                    ("evaluation.random_patterns", "evaluation.bootstrap", "evaluation.figures") + switches
                    + SAMPLE_KEYS + INFERENCE_KEYS,
                    stage_evaluate, "paper's protocol: Table 1", main_only=True, salt=tuple(KINDS)))
    st.append(Stage("report", ("evaluate",), ("run.name", "evaluation.random_patterns", "gofer.K", "gofer.selection"),
                    stage_report, "HTML report", main_only=True))
    return tuple(st)
