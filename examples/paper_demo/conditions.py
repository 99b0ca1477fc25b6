"""Every row of the demo's table: what is fitted, how strongly it is applied, and what it tests.

One config value per choice, so that a row can be switched without touching the pipeline:
:data:`DIMAS_SOLVER` is the primary DiMaS row's OT solver (POT's low-rank Sinkhorn at the
paper's parameters, reg 1e-4, rank min(n, m); switch to the native ``"lowrank"`` when it lands),
:data:`EXACT_SOLVER` the second DiMaS row's.

Kinds: ``paper`` (the paper's method), ``variant`` (the paper's method with another solver),
``baseline`` (the paper's linear baselines at full strength as in the paper's appendix: in the
flow-matching expert at layer -2, and the mean-difference also where the paper puts it, in the
VLM at every layer, ``vlm-mean-difference``, and the regression there too, ``vlm-regression``), ``control`` (tests what an effect is made of) and ``null``
(should do nothing specific: an effect of a null is what any perturbation of that size does).
"""

from __future__ import annotations

from dataclasses import dataclass

#: the primary DiMaS row's solver: the paper's low-rank Sinkhorn at its parameters, run natively
#: ("lowrank" reproduces POT's lowrank_sinkhorn, images within 1e-14; "pot-lowrank" runs POT)
DIMAS_SOLVER = "lowrank"
#: the exact-OT DiMaS row's solver
EXACT_SOLVER = "emd"
#: at most this many samples per tail go into the OT (the full run's tails are ~800 frames)
MAX_TAIL_SAMPLES = 600
#: the quick run's cap: POT's low-rank Sinkhorn at the paper's parameters (rank = min(n, m),
#: reg 1e-4, up to 5000 iterations) took 174 s for one 10-step fit at 60 samples per tail on
#: the loaded 2-core machine (docs/paper-demo.md, "Cost")
QUICK_MAX_TAIL_SAMPLES = 60
DIMAS_ALPHA = 0.5  # the paper's default
BASELINE_ALPHA = 1.0  # the paper's appendix: the baselines' full shift, no interpolation
FEATURES = ("speed", "z-displacement")
DIRECTIONS = ("decrease", "increase")


@dataclass(frozen=True)
class Row:
    name: str
    kind: str  # paper | variant | baseline | control | null
    alpha: float
    label: str


ROWS = (
    Row("dimas", "paper", DIMAS_ALPHA, f"DiMaS, {DIMAS_SOLVER} (the paper's solver and parameters)"),
    Row("dimas-exact", "variant", DIMAS_ALPHA, f"DiMaS, exact OT ({EXACT_SOLVER})"),
    Row("target-mean", "control", DIMAS_ALPHA, "CONTROL: DiMaS's gate, blend toward the target-tail mean"),
    Row("dimas-shuffled", "null", DIMAS_ALPHA, f"NULL: DiMaS ({DIMAS_SOLVER}) fitted on shuffled feature labels"),
    Row("mean-difference", "baseline", BASELINE_ALPHA, "FM mean-difference (layer -2, full shift)"),
    Row("random-direction", "null", BASELINE_ALPHA, "NULL: random direction, mean-difference's norm and gate"),
    Row("regression", "baseline", BASELINE_ALPHA, "FM regression (layer -2, full shift)"),
    Row(
        "vlm-mean-difference",
        "baseline",
        BASELINE_ALPHA,
        "VLM mean-difference (every VLM layer, token-averaged, gated, full shift: the paper's placement)",
    ),
    Row(
        "vlm-random-direction",
        "null",
        BASELINE_ALPHA,
        "NULL: random direction in the VLM, vlm-mean-difference's norm and gate at every layer",
    ),
    Row(
        "vlm-regression",
        "baseline",
        BASELINE_ALPHA,
        "VLM regression (every VLM layer, the ridge probe on the token mean, one shift for every token: the "
        "paper's placement)",
    ),
)
ROW = {r.name: r for r in ROWS}
#: the rows applied in the VLM (one artifact per VLM layer, all applied together in the prefix pass)
VLM_ROWS = ("vlm-mean-difference", "vlm-random-direction", "vlm-regression")

#: the paper's prompt baseline, one instruction suffix per (feature, direction)
PROMPTS = {
    ("speed", "decrease"): " Move slower.",
    ("speed", "increase"): " Move faster.",
    ("z-displacement", "decrease"): " Lift lower.",
    ("z-displacement", "increase"): " Lift higher.",
}

#: the paper's generalisation settings (DiMaS §4.2) run here
SETTINGS = {
    2: "Setting 2: fit on rollouts from the training init states of both tasks, evaluate on held-out init states",
    3: "Setting 3 (held-out task): fit on lift rollouts only, evaluate on place",
}


def artifact_name(feature: str, row: str, direction: str, setting: int = 2) -> str:
    tag = "" if setting == 2 else f"-setting{setting}"
    return f"{feature}-{row}-{direction}{tag}.steer.safetensors"


def vlm_artifact_name(feature: str, row: str, direction: str, layer: int) -> str:
    """One artifact per VLM layer of a VLM row (``speed-vlm-mean-difference-decrease.vlm2.steer.safetensors``)."""
    return f"{feature}-{row}-{direction}.vlm{int(layer)}.steer.safetensors"
