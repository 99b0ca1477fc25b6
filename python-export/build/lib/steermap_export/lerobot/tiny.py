"""Tiny, offline, randomly initialised LeRobot policies for tests and demos.

Nothing here touches the model hub: the SmolVLA backbone is described by a
local directory holding a SmolVLM ``config.json``, a word-level tokenizer and
the processor configs, and is built with ``load_vlm_weights=False``.

* :func:`write_tiny_vlm_dir` writes that directory (six small JSON files).
* :func:`build_tiny_smolvla` builds a stock ``SmolVLAPolicy`` on it (~1 M parameters),
  with LeRobot's stock pre/post processors.
* :func:`build_tiny_pi05_model` builds the pi0.5 module tree that the pi0.5 adapter
  hooks (``model.paligemma_with_expert.gemma_expert.model.layers``), made of LeRobot's
  own ``PiGemmaForCausalLM`` (adaRMS decoder layers), with a tiny Gemma config. pi0.5
  itself cannot be built tiny through ``PI05Config`` (its Gemma variants and vocabulary
  are hard-coded), so the surrounding ``PI05Pytorch`` is assembled without its
  ``__init__`` and runs LeRobot's real ``denoise_step``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

SPECIAL_TOKENS = [
    "<pad>",
    "<unk>",
    "<image>",
    "<fake_token_around_image>",
    "<global-img>",
    "<end_of_utterance>",
    "<row_1_col_1>",
]
WORDS = (
    "reach pick up put the red cube on green pad lift place move to a an it and of in do this "
    "quickly slowly at high low height fast slow please robot arm gripper open close"
).split()


def write_tiny_vlm_dir(
    path: str | Path,
    text_hidden: int = 128,
    text_layers: int = 4,
    vision_hidden: int = 64,
    vision_layers: int = 2,
    image_size: int = 64,
    patch_size: int = 16,
    scale_factor: int = 2,
) -> Path:
    """Write a local SmolVLM description (no weights) usable as ``SmolVLAConfig.vlm_model_name``."""
    from tokenizers import Tokenizer, models, pre_tokenizers

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    vocab = {tok: i for i, tok in enumerate(SPECIAL_TOKENS + [".", ",", "\n"] + WORDS)}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()]
    )
    tok.save(str(path / "tokenizer.json"))
    specials = {
        "fake_image_token": "<fake_token_around_image>",
        "image_token": "<image>",
        "global_image_token": "<global-img>",
        "end_of_utterance_token": "<end_of_utterance>",
    }
    (path / "tokenizer_config.json").write_text(
        json.dumps(
            {
                "tokenizer_class": "PreTrainedTokenizerFast",
                "pad_token": "<pad>",
                "unk_token": "<unk>",
                "model_max_length": 512,
                "extra_special_tokens": specials,
            }
        )
    )
    (path / "special_tokens_map.json").write_text(
        json.dumps({"pad_token": "<pad>", "unk_token": "<unk>", "additional_special_tokens": SPECIAL_TOKENS[2:]})
    )
    n_vocab = len(vocab)
    heads = 4
    config: dict[str, Any] = {
        "model_type": "smolvlm",
        "architectures": ["SmolVLMForConditionalGeneration"],
        "image_token_id": vocab["<image>"],
        "pad_token_id": vocab["<pad>"],
        "scale_factor": scale_factor,
        "vocab_size": n_vocab,
        "tie_word_embeddings": False,
        "text_config": {
            "model_type": "llama",
            "hidden_size": text_hidden,
            "intermediate_size": 2 * text_hidden,
            "num_hidden_layers": text_layers,
            "num_attention_heads": heads,
            "num_key_value_heads": 2,
            "head_dim": text_hidden // heads,
            "vocab_size": n_vocab,
            "pad_token_id": vocab["<pad>"],
            "max_position_embeddings": 1024,
            "rms_norm_eps": 1e-5,
        },
        "vision_config": {
            "model_type": "smolvlm_vision",
            "hidden_size": vision_hidden,
            "intermediate_size": 2 * vision_hidden,
            "num_hidden_layers": vision_layers,
            "num_attention_heads": 4,
            "image_size": image_size,
            "patch_size": patch_size,
        },
    }
    (path / "config.json").write_text(json.dumps(config))
    (path / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "image_processor_type": "SmolVLMImageProcessor",
                "do_image_splitting": False,
                "do_resize": True,
                "size": {"longest_edge": image_size},
                "max_image_size": {"longest_edge": image_size},
                "do_rescale": True,
                "do_normalize": True,
                "image_mean": [0.5, 0.5, 0.5],
                "image_std": [0.5, 0.5, 0.5],
            }
        )
    )
    seq_len = (image_size // patch_size) ** 2 // scale_factor**2
    (path / "processor_config.json").write_text(
        json.dumps({"processor_class": "SmolVLMProcessor", "image_seq_len": seq_len})
    )
    return path


def default_features(image_size: int = 64, state_dim: int = 8, action_dim: int = 7):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

    inputs = {
        f"{OBS_IMAGES}.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size)),
        OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
    }
    outputs = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}
    return inputs, outputs


def identity_stats(state_dim: int = 8, action_dim: int = 7) -> dict[str, dict[str, Any]]:
    """Normalisation stats that leave state and action unchanged (mean 0, std 1)."""
    import torch
    from lerobot.utils.constants import ACTION, OBS_STATE

    def st(n):
        return {
            "mean": torch.zeros(n),
            "std": torch.ones(n),
            "min": -torch.ones(n),
            "max": torch.ones(n),
            "q01": -torch.ones(n),
            "q99": torch.ones(n),
        }

    return {OBS_STATE: st(state_dim), ACTION: st(action_dim)}


def build_tiny_smolvla(
    vlm_dir: str | Path,
    seed: int = 0,
    chunk_size: int = 10,
    n_action_steps: int = 5,
    num_steps: int = 10,
    image_size: int = 64,
    state_dim: int = 8,
    action_dim: int = 7,
    num_vlm_layers: int = 4,
    num_expert_layers: int = -1,
    dataset_stats: dict | None = None,
    write_dir: bool = True,
):
    """A stock ``SmolVLAPolicy`` (random weights) and its stock pre/post processors.

    Returns ``(policy, preprocessor, postprocessor)``. ``vlm_dir`` is created with
    :func:`write_tiny_vlm_dir` when ``write_dir`` and it does not exist yet.
    """
    import torch
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    vlm_dir = Path(vlm_dir)
    if write_dir and not (vlm_dir / "config.json").exists():
        write_tiny_vlm_dir(vlm_dir, image_size=image_size)
    inputs, outputs = default_features(image_size, state_dim, action_dim)
    cfg = SmolVLAConfig(
        vlm_model_name=str(vlm_dir),
        load_vlm_weights=False,
        device="cpu",
        chunk_size=chunk_size,
        n_action_steps=n_action_steps,
        num_steps=num_steps,
        resize_imgs_with_padding=(image_size, image_size),
        num_vlm_layers=num_vlm_layers,
        num_expert_layers=num_expert_layers,
        max_state_dim=max(8, state_dim),
        max_action_dim=max(8, action_dim),
        tokenizer_max_length=24,
        input_features=inputs,
        output_features=outputs,
        push_to_hub=False,
    )
    torch.manual_seed(seed)
    policy = SmolVLAPolicy(cfg)
    policy.eval()
    stats = dataset_stats if dataset_stats is not None else identity_stats(state_dim, action_dim)
    pre, post = make_smolvla_pre_post_processors(cfg, dataset_stats=stats)
    return policy, pre, post


# --------------------------------------------------------------------------- pi0.5


def tiny_gemma_expert(
    hidden: int = 32, layers: int = 3, heads: int = 2, head_dim: int = 16, mlp: int = 64, seed: int = 0
):
    """LeRobot's ``PiGemmaForCausalLM`` (adaRMS decoder layers) with a tiny Gemma config."""
    import torch
    from lerobot.policies.pi_gemma import PiGemmaForCausalLM
    from transformers.models.auto.configuration_auto import CONFIG_MAPPING

    cfg = CONFIG_MAPPING["gemma"](
        head_dim=head_dim,
        hidden_size=hidden,
        intermediate_size=mlp,
        num_attention_heads=heads,
        num_hidden_layers=layers,
        num_key_value_heads=1,
        vocab_size=16,
        hidden_activation="gelu_pytorch_tanh",
        dtype="float32",
        use_adarms=True,
        adarms_cond_dim=hidden,
    )
    torch.manual_seed(seed)
    expert = PiGemmaForCausalLM(config=cfg)
    expert.model.embed_tokens = None
    # adaRMS modulation weights are zero-initialised by LeRobot (a trained model has
    # learnt them); give them small random values so the time conditioning matters.
    with torch.no_grad():
        for name, p in expert.named_parameters():
            if name.endswith("dense.weight"):
                p.normal_(0.0, 0.02)
    return expert.eval()


def build_tiny_pi05_model(
    hidden: int = 32,
    layers: int = 3,
    chunk_size: int = 50,
    max_action_dim: int = 8,
    num_steps: int = 10,
    seed: int = 0,
):
    """A ``PI05Pytorch`` whose action expert is a tiny adaRMS Gemma stack.

    Only the action-expert path is real: ``denoise_step`` (LeRobot's), the
    expert-only branch of ``PaliGemmaWithExpertModel.forward`` (LeRobot's), and the
    ``PiGemmaModel`` decoder layers (LeRobot's). The VLM prefix is empty (no
    PaliGemma is built); :func:`pi05_sample_actions` runs LeRobot's ``euler_integrate``
    over the real ``denoise_step`` with an empty prefix.
    """
    import torch
    from lerobot.policies.pi05.modeling_pi05 import PaliGemmaWithExpertModel, PI05Pytorch
    from torch import nn

    torch.manual_seed(seed)
    pwe = PaliGemmaWithExpertModel.__new__(PaliGemmaWithExpertModel)
    nn.Module.__init__(pwe)
    pwe.gemma_expert = tiny_gemma_expert(hidden=hidden, layers=layers, seed=seed)
    pwe.freeze_vision_encoder = False
    pwe.train_expert_only = False

    class _Cfg:  # the fields denoise_step / embed_suffix read
        pass

    c = _Cfg()
    c.chunk_size = chunk_size
    c.max_action_dim = max_action_dim
    c.num_inference_steps = num_steps
    c.min_period = 4e-3
    c.max_period = 4.0
    c.rtc_config = None

    model = PI05Pytorch.__new__(PI05Pytorch)
    nn.Module.__init__(model)
    model.config = c
    model.rtc_processor = None
    model.gradient_checkpointing_enabled = False
    model.paligemma_with_expert = pwe
    model.action_in_proj = nn.Linear(max_action_dim, hidden)
    model.action_out_proj = nn.Linear(hidden, max_action_dim)
    model.time_mlp_in = nn.Linear(hidden, hidden)
    model.time_mlp_out = nn.Linear(hidden, hidden)
    return model.eval()


def pi05_prefix_cache(model, batch_size: int = 1, prefix_len: int = 4, seed: int = 0):
    """A stand-in for the VLM prefix: random per-layer keys/values (a ``DynamicCache``).

    Returns ``(prefix_pad_masks, cache)`` as ``PI05Pytorch.sample_actions`` passes them
    to ``denoise_step`` after the PaliGemma prefill.
    """
    import torch
    from transformers import DynamicCache

    cfg = model.paligemma_with_expert.gemma_expert.config
    g = torch.Generator().manual_seed(seed)
    layers = []
    for _ in range(cfg.num_hidden_layers):
        shape = (batch_size, cfg.num_key_value_heads, prefix_len, cfg.head_dim)
        layers.append((torch.randn(shape, generator=g), torch.randn(shape, generator=g), None))
    return torch.ones(batch_size, prefix_len, dtype=torch.bool), DynamicCache(tuple(layers))


def pi05_sample_actions(model, noise, context_seed: int = 0, prefix_len: int = 4):
    """LeRobot's Euler integration over the real pi0.5 ``denoise_step``.

    The VLM prefix is replaced by :func:`pi05_prefix_cache` (``context_seed`` plays the
    role of the observation).
    """
    import torch
    from lerobot.policies.common.flow_matching import euler_integrate

    masks, cache = pi05_prefix_cache(model, noise.shape[0], prefix_len, context_seed)
    with torch.no_grad():
        return euler_integrate(
            lambda x_t, t: model.denoise_step(
                prefix_pad_masks=masks, past_key_values=cache, x_t=x_t, timestep=t
            ),
            noise,
            model.config.num_inference_steps,
            rtc_processor=None,
            rtc_enabled=False,
        )


def _tiny_pi05_policy_cls():
    import torch
    from torch import nn

    class TinyPI05Policy(nn.Module):
        """A policy-shaped wrapper around :func:`build_tiny_pi05_model` (for rollouts in tests).

        ``config.type == "pi05"``, so the pi0.5 adapter applies; the action expert runs
        through LeRobot's real ``PI05Pytorch.denoise_step``. The VLM prefix is replaced by
        keys/values computed from ``observation.state`` by one linear layer (set as the
        instance attribute ``model.sample_actions``, which is where the flow model's chunk
        starts, as in LeRobot). ``select_action`` keeps LeRobot's action queue semantics.
        """

        name = "pi05"

        def __init__(
            self,
            hidden: int = 32,
            layers: int = 3,
            chunk_size: int = 50,
            n_action_steps: int = 10,
            num_steps: int = 10,
            state_dim: int = 8,
            action_dim: int = 7,
            max_action_dim: int = 8,
            prefix_len: int = 4,
            seed: int = 0,
        ):
            super().__init__()
            from collections import deque

            self._deque = deque
            self.model = build_tiny_pi05_model(
                hidden=hidden, layers=layers, chunk_size=chunk_size, max_action_dim=max_action_dim,
                num_steps=num_steps, seed=seed,
            )
            cfg = self.model.config
            cfg.type = "pi05"
            cfg.n_action_steps = n_action_steps
            cfg.action_dim = action_dim
            self.config = cfg
            ecfg = self.model.paligemma_with_expert.gemma_expert.config
            self._kv_shape = (ecfg.num_hidden_layers, 2, ecfg.num_key_value_heads, prefix_len, ecfg.head_dim)
            n = 1
            for s in self._kv_shape:
                n *= s
            torch.manual_seed(seed + 1)
            self.context = nn.Linear(state_dim, n)
            self.model.sample_actions = self._sample_actions
            self.reset()

        def reset(self):
            self._queue = self._deque(maxlen=self.config.n_action_steps)

        def _sample_actions(self, state, noise=None):
            from lerobot.policies.common.flow_matching import euler_integrate
            from transformers import DynamicCache

            b = state.shape[0]
            kv = self.context(state.float()).view(b, *self._kv_shape)
            cache = DynamicCache(tuple((kv[:, i, 0], kv[:, i, 1], None) for i in range(self._kv_shape[0])))
            masks = torch.ones(b, self._kv_shape[3], dtype=torch.bool)
            if noise is None:
                noise = torch.randn(b, self.config.chunk_size, self.config.max_action_dim)
            return euler_integrate(
                lambda x_t, t: self.model.denoise_step(
                    prefix_pad_masks=masks, past_key_values=cache, x_t=x_t, timestep=t
                ),
                noise,
                self.config.num_inference_steps,
                rtc_processor=None,
                rtc_enabled=False,
            )

        @torch.no_grad()
        def predict_action_chunk(self, batch, noise=None):
            state = batch["observation.state"]
            return self.model.sample_actions(state, noise=noise)[:, :, : self.config.action_dim]

        @torch.no_grad()
        def select_action(self, batch, noise=None):
            if len(self._queue) == 0:
                actions = self.predict_action_chunk(batch, noise=noise)[:, : self.config.n_action_steps]
                self._queue.extend(actions.transpose(0, 1))
            return self._queue.popleft()

    return TinyPI05Policy


def build_tiny_pi05_policy(**kwargs):
    """A :class:`TinyPI05Policy` (see :func:`_tiny_pi05_policy_cls`); kwargs go to its constructor."""
    return _tiny_pi05_policy_cls()(**kwargs).eval()
