"""What LeRobot's stock PI05Policy costs at the smallest size its config accepts (CPU, float32).

    .venv/bin/python python-export/benchmarks/pi05_stock.py [--image-size 28] [--threads 2]

Prints one JSON object: parameters (total and per part), build time, the time of one
``predict_action_chunk`` (10 denoising steps, chunk 50) with and without the steermap capture and
steering hooks, and the peak resident memory. The builder is the tests' (tests/helpers/stock_pi05.py).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--image-size", type=int, default=28)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--paligemma-variant", default=None, help="default: the smallest working (gemma_2b)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    from helpers.artifacts import write_always_on_artifact
    from helpers.stock_pi05 import build_stock_pi05, stock_pi05_batch, stock_pi05_noise
    from steermap_export.lerobot import ExpertHooks
    from steermap_export.lerobot.steering import load_steering

    t = time.perf_counter()
    extra = {"paligemma_variant": args.paligemma_variant} if args.paligemma_variant else {}
    policy = build_stock_pi05(image_size=args.image_size, dtype=args.dtype, **extra)
    build_s = time.perf_counter() - t
    pwe = policy.model.paligemma_with_expert
    parts = {
        "vision_tower": pwe.paligemma.model.vision_tower,
        "vlm_language_model": pwe.paligemma.model.language_model,
        "gemma_expert": pwe.gemma_expert,
    }
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    batch, noise = stock_pi05_batch(policy), stock_pi05_noise(policy)
    with torch.no_grad():
        t = time.perf_counter()
        policy.predict_action_chunk(batch, noise=noise.clone())
        fwd_s = time.perf_counter() - t
        with tempfile.TemporaryDirectory() as d:
            art = write_always_on_artifact(Path(d) / "a.steer.safetensors", policy, layer=-2)
            with ExpertHooks(policy) as hooks:
                hooks.capture(-2)
                load_steering(policy, art, alpha=0.5).install(hooks)
                t = time.perf_counter()
                policy.predict_action_chunk(batch, noise=noise.clone())
                hooked_s = time.perf_counter() - t
    out = {
        "lerobot": __import__("lerobot").__version__,
        "torch_threads": args.threads,
        "image_size": args.image_size,
        "dtype": args.dtype,
        "variants": [policy.config.paligemma_variant, policy.config.action_expert_variant],
        "parameters": count(policy),
        "parameters_by_part": {k: count(m) for k, m in parts.items()},
        "build_s": round(build_s, 1),
        "predict_action_chunk_s": round(fwd_s, 1),
        "predict_action_chunk_hooked_s": round(hooked_s, 1),
        "peak_rss_gib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 1),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
