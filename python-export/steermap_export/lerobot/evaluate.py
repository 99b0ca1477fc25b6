"""Baseline vs steered (and prompt-steered) rollouts on the same seeds: stats and a box plot.

Conditions (all on the same (env, seed) runs, so episodes pair up):

* ``baseline``: the stock policy;
* ``steered``: an artifact applied at its layer with ``alpha`` (per-step gate log kept);
* ``prompt:<name>``: the paper's non-representational baseline, the instruction with
  a sentence appended (:data:`PROMPTS`).

Per episode: success, and the feature value computed from the executed actions
(:data:`steermap_export.data.features.EPISODE_FEATURES`: ``speed`` is the mean over frames
of sqrt(dx^2+dy^2+dz^2), ``z-displacement`` the sum over frames of |dz|). Per condition: success rate, mean feature, the change from the
baseline and the paired t-test p-value (``scipy.stats.ttest_rel``) against the
baseline's episodes. The plot shows the per-episode feature distributions (box
plots, opaque when p < 0.01), annotated with SR and p, like the paper's figures.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._util import json_safe
from ..data.features import EPISODE_FEATURES, episode_speed, episode_z_displacement
from .hooks import ExpertHooks
from .rollout import Episode, run_episode

PROMPTS = {
    "faster": " Do this quickly.",
    "slower": " Do this slowly.",
    "higher": " Do this at high height.",
    "lower": " Do this at low height.",
}


@dataclass
class ConditionStats:
    name: str
    n_episodes: int
    success_rate: float
    feature_mean: float
    feature_std: float
    delta_mean: float
    p_value: float | None
    gate_fire_rate: float | None
    alpha: float | None = None
    task_suffix: str = ""


def run_condition(
    policy,
    runs: list[tuple[Any, int]],
    steering=None,
    task_suffix: str = "",
    preprocessor=None,
    postprocessor=None,
    env_preprocessor=None,
    env_postprocessor=None,
    max_steps: int | None = None,
    progress: bool = True,
    desc: str = "episodes",
) -> list[Episode]:
    from tqdm.auto import tqdm

    episodes = []
    with ExpertHooks(policy) as hooks:
        if steering is not None:
            steering.install(hooks)
        for env, seed in tqdm(runs, desc=desc, disable=not progress):
            episodes.append(
                run_episode(
                    policy,
                    env,
                    seed,
                    hooks,
                    preprocessor=preprocessor,
                    postprocessor=postprocessor,
                    env_preprocessor=env_preprocessor,
                    env_postprocessor=env_postprocessor,
                    task_suffix=task_suffix,
                    max_steps=max_steps,
                )
            )
    return episodes


def episode_values(episodes: list[Episode], feature: str) -> np.ndarray:
    f = EPISODE_FEATURES[feature]
    return np.array([f(ep.actions) for ep in episodes], dtype=np.float64)


def paired_p(base: np.ndarray, other: np.ndarray) -> float | None:
    from scipy import stats

    if len(base) != len(other) or len(base) < 2:
        return None
    diff = other - base
    if np.allclose(diff, diff[0]):  # identical shifts: t undefined
        return 1.0 if diff[0] == 0 else 0.0
    p = float(stats.ttest_rel(other, base).pvalue)
    return p if math.isfinite(p) else None


def summarize(
    conditions: dict[str, list[Episode]],
    feature: str,
    steer_layer: int | None = None,
    alphas: dict | None = None,
    suffixes: dict | None = None,
) -> list[ConditionStats]:
    base = episode_values(conditions["baseline"], feature)
    out = []
    for name, eps in conditions.items():
        v = episode_values(eps, feature)
        gate = None
        if steer_layer is not None and name.startswith("steered"):
            rates = [ep.gate_rate(steer_layer) for ep in eps]
            rates = [r for r in rates if not math.isnan(r)]
            gate = float(np.mean(rates)) if rates else None
        out.append(
            ConditionStats(
                name=name,
                n_episodes=len(eps),
                success_rate=float(np.mean([ep.success for ep in eps])) if eps else float("nan"),
                feature_mean=float(np.mean(v)) if len(v) else float("nan"),
                feature_std=float(np.std(v)) if len(v) else float("nan"),
                delta_mean=float(np.mean(v) - np.mean(base)) if len(v) else float("nan"),
                p_value=None if name == "baseline" else paired_p(base, v),
                gate_fire_rate=gate,
                alpha=(alphas or {}).get(name),
                task_suffix=(suffixes or {}).get(name, ""),
            )
        )
    return out


def plot(
    conditions: dict[str, list[Episode]],
    stats: list[ConditionStats],
    feature: str,
    path: str | Path,
    title: str | None = None,
) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(conditions)
    data = [episode_values(conditions[n], feature) for n in names]
    by = {s.name: s for s in stats}
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(names), 4.0), dpi=100)
    bp = ax.boxplot(data, patch_artist=True, widths=0.6)
    ax.set_xticks(range(1, len(names) + 1), names, rotation=15)
    colors = {"baseline": "#777777"}
    for k, (patch, n) in enumerate(zip(bp["boxes"], names)):
        s = by[n]
        base_color = colors.get(n, "#1f77b4" if s.delta_mean <= 0 else "#d62728")
        significant = s.p_value is not None and s.p_value < 0.01
        patch.set_facecolor(base_color)
        patch.set_alpha(0.85 if (n == "baseline" or significant) else 0.3)
        ymax = np.nanmax(data[k]) if len(data[k]) else 0.0
        p_txt = "" if s.p_value is None else ("\np<0.001" if s.p_value < 1e-3 else f"\np={s.p_value:.3f}")
        ax.annotate(
            f"SR {100 * s.success_rate:.0f}%{p_txt}",
            (k + 1, ymax),
            textcoords="offset points",
            xytext=(0, 6),
            ha="center",
            fontsize=8,
        )
        ax.scatter(
            np.full(len(data[k]), k + 1) + np.linspace(-0.12, 0.12, len(data[k])),
            data[k],
            s=8,
            color="black",
            alpha=0.5,
            zorder=3,
        )
    ax.set_ylabel({"speed": "mean speed (|a_xyz|)", "z-displacement": "accumulated |dz|"}.get(feature, feature))
    ax.set_title(title or f"{feature}: per-episode distribution")
    ymin, ymax = ax.get_ylim()
    ax.set_ylim(ymin, ymax + 0.15 * (ymax - ymin))
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def evaluate(
    policy,
    runs: list[tuple[Any, int]],
    output_dir: str | Path,
    feature: str = "speed",
    steering=None,
    prompts: list[str] | tuple[str, ...] = (),
    preprocessor=None,
    postprocessor=None,
    env_preprocessor=None,
    env_postprocessor=None,
    max_steps: int | None = None,
    progress: bool = True,
    extra: dict | None = None,
) -> dict:
    """Run the conditions, write ``stats.json``, ``episodes.csv``, ``gate_log.jsonl`` and ``{feature}.png``."""
    if feature not in EPISODE_FEATURES:
        raise ValueError(f"unknown feature {feature!r}; known: {sorted(EPISODE_FEATURES)}")
    for p in prompts:
        if p not in PROMPTS:
            raise ValueError(f"unknown prompt {p!r}; known: {sorted(PROMPTS)}")
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    kw = dict(
        preprocessor=preprocessor,
        postprocessor=postprocessor,
        env_preprocessor=env_preprocessor,
        env_postprocessor=env_postprocessor,
        max_steps=max_steps,
        progress=progress,
    )
    conditions: dict[str, list[Episode]] = {"baseline": run_condition(policy, runs, desc="baseline", **kw)}
    alphas: dict[str, float] = {}
    suffixes: dict[str, str] = {}
    if steering is not None:
        name = f"steered(alpha={steering.alpha:g})"
        conditions[name] = run_condition(policy, runs, steering=steering, desc=name, **kw)
        alphas[name] = steering.alpha
    for p in prompts:
        name = f"prompt:{p}"
        conditions[name] = run_condition(policy, runs, task_suffix=PROMPTS[p], desc=name, **kw)
        suffixes[name] = PROMPTS[p]
    layer = steering.layer if steering is not None else None
    stats = summarize(conditions, feature, steer_layer=layer, alphas=alphas, suffixes=suffixes)
    png = plot(conditions, stats, feature, out / f"{feature}.png")

    with open(out / "episodes.csv", "w") as f:
        f.write("condition,task,seed,success,n_frames,speed,z_displacement,gate_fire_rate\n")
        for name, eps in conditions.items():
            for ep in eps:
                a = ep.actions
                g = ep.gate_rate(layer) if layer is not None else float("nan")
                f.write(
                    f"{name},{json.dumps(ep.task)},{ep.seed},{int(ep.success)},{len(ep.frames)},"
                    f"{episode_speed(a):.6g},{episode_z_displacement(a):.6g},{g:.6g}\n"
                )
    if steering is not None:
        with open(out / "gate_log.jsonl", "w") as f:
            name = next(n for n in conditions if n.startswith("steered"))
            for e, ep in enumerate(conditions[name]):
                for t, fr in enumerate(ep.frames):
                    fired = fr.steered.get(layer)
                    f.write(
                        json.dumps(
                            {
                                "episode": e,
                                "seed": ep.seed,
                                "frame": t,
                                "chunk": fr.chunk,
                                "token": fr.token,
                                "fired": None if fired is None else [bool(x) for x in fired],
                            }
                        )
                        + "\n"
                    )
    result = {
        "feature": feature,
        "n_runs": len(runs),
        "conditions": [json_safe(asdict(s)) for s in stats],
        "plot": str(png),
        "steering": None
        if steering is None
        else {
            "layer": steering.layer,
            "alpha": steering.alpha,
            "method": steering.manifest.get("method"),
            "direction": steering.manifest.get("feature", {}).get("direction"),
            "feature": steering.manifest.get("feature", {}).get("name"),
        },
        **(extra or {}),
    }
    (out / "stats.json").write_text(json.dumps(result, indent=2))
    result["episodes"] = conditions
    return result
