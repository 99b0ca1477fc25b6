"""Per flow-matching step: the native binding vs pure Rust, the numpy reference and the paper's
torch code path, on the paper-sized artifact (n = 3500, d = 720, 10 steps), in one run.

    python python-export/benchmarks/native_binding.py [--artifact FILE] [--quick]

(``scripts/bench-python.sh`` runs it.) Three workloads, each per flow-matching step (one call):

* ``1 token``: T = [0], per-token gate, a block of 1 token (SmolVLA style);
* ``10 tokens, majority``: T = 0..9, majority aggregation, a block of 50 tokens (pi0.5 style);
* ``batch of 8``: eight 1-token blocks, one call of the binding ((8, 1, d)); for the runtimes
  without a batch call (Rust CLI, reference, paper path) eight calls.

Rows: ``steermap bench`` (the Rust CLI, pure Rust), the binding on numpy (``Steerer.apply``), the
binding through the LeRobot hook on torch tensors (``ExpertHooks._apply_steer`` with the native
backend's ``steer_tensor``), the numpy reference (``steermap_export.reference.Steerer``), and the
paper's torch path: ``SVC(kernel="linear", probability=True).predict_proba`` gate, broadcast
nearest neighbour (``torch.cdist`` + ``argmin`` over the source samples), then the coupling row
times the target samples (``coupling[i] @ Xt``) and the blend. Everything single-threaded
(``torch.set_num_threads(1)``; the Rust core is single-threaded per call). Inputs: per step, a
perturbed source row for every selected token (the gate fires), N(0, 1) elsewhere, as
``steermap bench`` builds them.

Last, the hook's overhead on a tiny SmolVLA forward (``predict_action_chunk``, 10 flow-matching
steps, an always-on DiMaS artifact): steered forward time minus plain forward time, as a
fraction of the plain forward.
"""

from __future__ import annotations

import argparse
import copy
import json
import re
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ------------------------------------------------------------------ inputs


def variant(art, tokens: list[int], aggregation: str):
    """The artifact with other selected tokens / aggregation (same samples and gates)."""
    from steermap_export.reference import Artifact

    man = copy.deepcopy(art.manifest)
    man["target"]["tokens"] = tokens
    man["gate"]["aggregation"] = aggregation
    return Artifact(man, dict(art.tensors))


def make_blocks(art, n_tokens: int, per_step: int, seed: int = 42) -> list[list[np.ndarray]]:
    """Per step, ``per_step`` (n_tokens, d) blocks: perturbed source rows at the selected tokens."""
    rng = np.random.default_rng(seed)
    d, tokens = art.manifest["target"]["hidden_size"], art.manifest["target"]["tokens"]
    out = []
    for m in range(art.manifest["target"]["num_steps"]):
        X = art.f32(f"steps.{m}.source")
        blocks = []
        for b in range(per_step):
            h = rng.normal(size=(n_tokens, d)).astype(np.float32)
            for ti, p in enumerate(tokens):
                row = X[(b * 7919 + ti * 104_729) % X.shape[0]]
                scale = float(np.sqrt((row.astype(np.float64) ** 2).mean()))
                h[p] = row + 0.01 * scale * rng.normal(size=d)
            blocks.append(h)
        out.append(blocks)
    return out


def timed(fn, calls: list, reps: int) -> float:
    """Mean µs of ``fn(*args)`` over ``reps`` passes of ``calls``; ``prep(args)`` outside timing."""
    total, count = 0.0, 0
    for _ in range(reps):
        for prep, args in calls:
            prep()
            t = time.perf_counter_ns()
            fn(*args)
            total += time.perf_counter_ns() - t
            count += 1
    return total / count / 1e3


# ------------------------------------------------------------------ runtimes


def rust_bench(path: Path, n_tokens: int, iters: int) -> float:
    cli = REPO / "target" / "release" / "steermap"
    r = subprocess.run(
        [str(cli), "bench", str(path), "--tokens", str(n_tokens), "--iters", str(iters), "--alpha", "0.5"],
        capture_output=True,
        text=True,
        check=True,
    )
    m = re.search(r"mean ([0-9.]+) us", r.stdout)
    fired = re.search(r"gate fired on (\d+)/(\d+)", r.stdout)
    if not m or not fired or fired.group(1) != fired.group(2):
        raise SystemExit(f"unexpected steermap bench output:\n{r.stdout}")
    return float(m.group(1))


def binding_numpy(path: Path, blocks, batch: int | None, reps: int) -> float:
    import steermap

    s = steermap.read_file(path).prepare()
    calls = []
    for m, per in enumerate(blocks):
        if batch:
            src = np.stack(per[:batch])
        else:
            src = per[0]
        buf = src.copy()
        n = src.shape[-2]
        calls.append((lambda buf=buf, src=src: np.copyto(buf, src), (m, buf, n, 0.5)))
    for _, args in calls:  # warm-up, and every gate fires
        st = s.apply(*args)
        assert all(st) if batch else st, st
    return timed(s.apply, calls, reps)


def binding_hook(path: Path, blocks, batch: int | None, reps: int) -> float:
    import torch

    from steermap_export.lerobot.hooks import ExpertHooks, SteerBinding
    from steermap_export.lerobot.steering import BACKENDS

    be = BACKENDS["native"](str(path))
    binding = SteerBinding(apply=be.apply, alpha=0.5, steer_tensor=be.steer_tensor)
    calls = []
    for m, per in enumerate(blocks):
        src = torch.from_numpy(np.stack(per[:batch]) if batch else per[0][None].copy())
        h = src.clone()
        calls.append((lambda h=h, src=src: h.copy_(src), (binding, m, h)))
    with torch.inference_mode():
        for _, args in calls:
            out, log_ = ExpertHooks._apply_steer(*args)
            assert out is not None and all(log_), log_
        return timed(ExpertHooks._apply_steer, calls, reps)


def reference(art, blocks, batch: int | None, reps: int) -> float:
    from steermap_export.reference import Steerer

    s = Steerer(art)
    calls = []
    for m, per in enumerate(blocks):
        todo = per[:batch] if batch else per[:1]
        n = todo[0].shape[0]

        def run(m=m, todo=todo, n=n):
            for h in todo:
                s.apply(m, h, n, 0.5)

        calls.append((_noop, (run,)))
    for _, (run,) in calls:
        run()
    return timed(lambda run: run(), calls, reps)


def _noop() -> None:
    pass


class PaperTorchPath:
    """The paper's inference-time code path (Section 3, Appendix "Computational Cost"):
    ``SVC.predict_proba`` gate, nearest source sample by broadcast distance, coupling row times
    the target samples, the alpha blend."""

    def __init__(self, art, seed: int = 0, fit_per_class: int = 1000):
        import torch
        from sklearn.svm import SVC

        rng = np.random.default_rng(seed)
        man = art.manifest
        self.tokens = list(man["target"]["tokens"])
        self.majority = man["gate"]["aggregation"] == "majority"
        self.steps = []
        # One gate and one coupling shared by every step (per-step cost is what is timed; fitting
        # ten SVCs and holding ten 3500 x 3500 couplings would only slow the benchmark down).
        X = art.f32("steps.0.source")
        Y = art.f32("steps.0.image")
        pick = rng.choice(X.shape[0], size=min(fit_per_class, X.shape[0]), replace=False)
        with warnings.catch_warnings():  # sklearn >= 1.9 deprecates probability=True; the paper used it
            warnings.simplefilter("ignore", FutureWarning)
            svc = SVC(C=0.1, kernel="linear", probability=True, random_state=0)
        svc.fit(np.concatenate([X[pick], Y[pick]]), np.r_[np.ones(len(pick)), np.zeros(len(pick))])
        self.n_support = int(svc.n_support_.sum())
        n, r = X.shape[0], 32
        Q, R = rng.random((n, r)), rng.random((n, r))
        coupling = (Q / r) @ R.T
        coupling /= coupling.sum(axis=1, keepdims=True)
        for m in range(man["target"]["num_steps"]):
            self.steps.append(
                (
                    svc,
                    torch.from_numpy(art.f32(f"steps.{m}.source").copy()),
                    torch.from_numpy(coupling.astype(np.float32)),
                    torch.from_numpy(art.f32(f"steps.{m}.image").copy()),  # the target samples Xt
                )
            )

    def apply(self, m: int, h, alpha: float) -> list[int]:
        import torch

        svc, Xs, coupling, Xt = self.steps[m]
        idx = self.tokens
        x = h[idx]  # (k, d)
        p_src = svc.predict_proba(x.numpy())[:, list(svc.classes_).index(1.0)]
        fire = p_src >= 0.5
        if self.majority:
            fire[:] = 2 * int(fire.sum()) > len(idx)
        sel = [p for p, f in zip(idx, fire, strict=True) if f]
        if sel:
            xs = h[sel]
            i = torch.cdist(xs, Xs).argmin(dim=1)  # broadcast nearest neighbour
            y = coupling[i] @ Xt  # the coupling row times the targets
            h[sel] = (1.0 - alpha) * xs + alpha * y
        return sel


def paper_path(art, blocks, batch: int | None, reps: int) -> tuple[float, int]:
    import torch

    pp = PaperTorchPath(art)
    calls = []
    for m, per in enumerate(blocks):
        todo = [torch.from_numpy(b.copy()) for b in (per[:batch] if batch else per[:1])]
        srcs = [t.clone() for t in todo]

        def prep(todo=todo, srcs=srcs):
            for t, s in zip(todo, srcs, strict=True):
                t.copy_(s)

        def run(m=m, todo=todo):
            for t in todo:
                pp.apply(m, t, 0.5)

        calls.append((prep, (run,)))
    with torch.no_grad():
        for prep, (run,) in calls:
            prep()
            run()
        return timed(lambda run: run(), calls, reps), pp.n_support


# ------------------------------------------------------------------ tiny SmolVLA


def hook_overhead(reps: int) -> dict:
    import tempfile

    import torch

    sys.path.insert(0, str(REPO / "python-export" / "tests"))
    from helpers.artifacts import write_always_on_artifact
    from steermap_export.lerobot import ExpertHooks
    from steermap_export.lerobot.steering import load_steering
    from steermap_export.lerobot.tiny import build_tiny_smolvla

    tmp = Path(tempfile.mkdtemp())
    policy, pre, _ = build_tiny_smolvla(tmp / "tiny_vlm", seed=0)
    g = torch.Generator().manual_seed(1)
    batch = pre(
        {
            "observation.images.image": torch.rand(1, 3, 64, 64, generator=g),
            "observation.state": torch.randn(1, 8, generator=g),
            "task": ["pick up the red cube"],
        }
    )
    c = policy.config
    noise = torch.randn(1, c.chunk_size, c.max_action_dim, generator=torch.Generator().manual_seed(3))
    art = write_always_on_artifact(tmp / "a.steer.safetensors", policy, layer=-2, method="dimas", n_source=256)

    def forward():
        with torch.inference_mode():
            policy.predict_action_chunk(batch, noise=noise.clone())

    # Interleaved (plain, native, reference) rounds, minimum per condition: robust to other load.
    hooks = {}
    for name in ("native", "reference"):
        plan = load_steering(policy, art, alpha=0.5, backend=name)
        hooks[name] = ExpertHooks(policy)
        plan.install(hooks[name])
    times = {"plain": [], "native": [], "reference": []}
    for r in range(reps + 2):
        for name in times:
            h = hooks.get(name)
            if h is not None:
                h.install()
            t = time.perf_counter()
            forward()
            dt = time.perf_counter() - t
            if h is not None:
                h.remove()
            if r >= 2:  # warm-up rounds
                times[name].append(dt)
    res = {"num_steps": int(c.num_steps)}
    for name, ts in times.items():
        res[f"{name}_ms"] = float(min(ts)) * 1e3
    res["d"] = int(plan.manifest["target"]["hidden_size"])
    res["tokens"] = plan.manifest["target"]["tokens"]
    for name in ("native", "reference"):
        res[f"{name}_overhead"] = (res[f"{name}_ms"] - res["plain_ms"]) / res["plain_ms"]
    return res


# ------------------------------------------------------------------ main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--artifact", default=str(REPO / "target" / "bench" / "paper-structured.steer.safetensors"))
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--json", default=None, help="also write the numbers here")
    a = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from steermap_export.reference import read_file, write_file

    path = Path(a.artifact)
    if not path.exists():
        raise SystemExit(f"{path} missing: python -m steermap_export.reference.bench --write {path}")
    art = read_file(str(path))
    maj = variant(art, list(range(10)), "majority")
    maj_path = path.with_name(path.name.replace(".steer.safetensors", "-10tok-majority.steer.safetensors"))
    write_file(str(maj_path), maj)

    q = a.quick
    workloads = [
        ("1 token", art, path, 1, None),
        ("10 tokens, majority", maj, maj_path, 50, None),
        ("batch of 8", art, path, 1, 8),
    ]
    rows = {}
    for name, A, p, n_tokens, batch in workloads:
        log(f"== {name}")
        blocks = make_blocks(A, n_tokens, per_step=batch or 1)
        r = {}
        r["rust"] = rust_bench(p, n_tokens, 2000 if q else 10000) * (batch or 1)
        r["binding_numpy"] = binding_numpy(p, blocks, batch, 50 if q else 300)
        r["binding_hook_torch"] = binding_hook(p, blocks, batch, 50 if q else 300)
        r["reference"] = reference(A, blocks, batch, 1 if q else 3)
        r["paper_torch"], r["paper_svc_support_vectors"] = paper_path(A, blocks, batch, 2 if q else 10)
        rows[name] = r
        log("   " + ", ".join(f"{k} {v:.1f}" for k, v in r.items()))
    log("== tiny SmolVLA forward with the hook")
    tiny = hook_overhead(5 if q else 20)

    print("\nPer flow-matching step (one call; µs, mean; single thread). Ratios: binding / Rust; others / binding.\n")
    print(
        "| workload | Rust `steermap bench` | binding, numpy | binding via LeRobot hook, torch | numpy reference | paper torch path |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name, r in rows.items():
        b = r["binding_numpy"]
        print(
            f"| {name} | {r['rust']:.1f} | {b:.1f} ({b / r['rust']:.2f}× Rust) | {r['binding_hook_torch']:.1f} "
            f"({r['binding_hook_torch'] / r['rust']:.2f}× Rust) | {r['reference']:.0f} ({r['reference'] / b:.0f}×) "
            f"| {r['paper_torch']:.0f} ({r['paper_torch'] / b:.0f}×) |"
        )
    print(
        f"\nTiny SmolVLA `predict_action_chunk` ({tiny['num_steps']} flow-matching steps, d = {tiny['d']}, "
        f"tokens {tiny['tokens']}, always-on DiMaS, minimum of interleaved runs): plain {tiny['plain_ms']:.2f} ms; "
        f"steered, native {tiny['native_ms']:.2f} ms (overhead {100 * tiny['native_overhead']:.1f} % of the forward); "
        f"steered, reference {tiny['reference_ms']:.2f} ms (overhead {100 * tiny['reference_overhead']:.1f} %)."
    )
    sv = {r["paper_svc_support_vectors"] for r in rows.values()}
    print(
        f"Paper path gate: SVC(C=0.1, linear, probability=True) fitted on 1000 + 1000 samples, {sorted(sv)} support vectors."
    )
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "tiny_smolvla": tiny}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
