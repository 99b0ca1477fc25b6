"""Test-only: LeRobot's stock ``PI05Policy``, built offline from its own ``PI05Config``.

Nothing here is replaced or assembled by hand: ``PI05Policy.__init__`` builds ``PI05Pytorch`` and
``PaliGemmaWithExpertModel`` from the config, with transformers' local PaliGemma and Gemma configs
(``CONFIG_MAPPING``), random weights, no hub call.

Size: the Gemma variants are a fixed table (``modeling_pi05.get_gemma_config``: ``gemma_300m``,
``gemma_2b``; ``PI05Config.__post_init__`` rejects anything else) and SigLIP's depth, width and
``projection_dim = 2048`` are hard-coded in ``PaliGemmaWithExpertModel.__init__``. The config
accepts ``paligemma_variant="gemma_300m"``, but such a policy cannot run: the projector's 2048-wide
image tokens meet 1024-wide text embeddings in ``embed_prefix`` (``torch.cat`` size mismatch).
So the smallest *working* pi0.5 is the real one: PaliGemma ``gemma_2b`` + expert ``gemma_300m``,
about 3 B parameters (:data:`SMALLEST`). What can be small is the input: the image resolution (a
config field; one SigLIP patch is 14 px) and the prompt. Costs: ``benchmarks/pi05_stock.py``.

The only hub-bound piece of pi0.5 is its processor's PaliGemma tokenizer
(``processor_pi05.make_pi05_pre_post_processors`` → ``TokenizerProcessorStep`` with
``google/paligemma-3b-pt-224``); the batches here carry language tokens already, which is what the
processor would produce, so the policy runs without it.
"""

from __future__ import annotations

#: the smallest variants that run (gemma_300m as the VLM is accepted by the config but fails in embed_prefix)
SMALLEST = {"paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m"}


def build_stock_pi05(image_size: int = 28, action_dim: int = 7, state_dim: int = 8, seed: int = 0, **overrides):
    """``PI05Policy(PI05Config(...))`` at the smallest working variants, on CPU, eval mode.

    ``overrides`` go to ``PI05Config`` (e.g. ``dtype="bfloat16"``, ``paligemma_variant``)."""
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    kw = {**SMALLEST, "dtype": "float32", **overrides}
    cfg = PI05Config(
        **kw,
        device="cpu",
        image_resolution=(image_size, image_size),
        input_features={
            "observation.images.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
    )
    torch.manual_seed(seed)
    policy = PI05Policy(cfg)
    # adaRMS modulation weights are zero-initialised by LeRobot (a trained model has learnt them);
    # small random values make the time conditioning, hence each denoising step, matter.
    with torch.no_grad():
        for name, p in policy.model.paligemma_with_expert.gemma_expert.named_parameters():
            if name.endswith("dense.weight"):
                p.normal_(0.0, 0.02)
    return policy.eval()


def stock_pi05_batch(policy, n_tokens: int = 6, seed: int = 0) -> dict:
    """One observation as the pi0.5 processor would hand it over: image in [0, 1], language tokens, mask."""
    import torch

    g = torch.Generator().manual_seed(seed)
    res = policy.config.image_resolution
    return {
        "observation.images.image": torch.rand(1, 3, *res, generator=g),
        "observation.state": torch.rand(1, 8, generator=g),
        "observation.language.tokens": torch.randint(1, 1000, (1, n_tokens), generator=g),
        "observation.language.attention_mask": torch.ones(1, n_tokens, dtype=torch.bool),
    }


def stock_pi05_noise(policy, seed: int = 0):
    import torch

    c = policy.config
    return torch.randn(1, c.chunk_size, c.max_action_dim, generator=torch.Generator().manual_seed(seed))
