"""A tiny, offline, randomly initialised SmolVLA (``--policy.path=tiny:smolvla``, smoke tests,
and the starting point of the paper demo's training).

Nothing here touches the model hub: the SmolVLA backbone is described by a
local directory holding a SmolVLM ``config.json``, a word-level tokenizer and
the processor configs, and is built with ``load_vlm_weights=False``.

* :func:`write_tiny_vlm_dir` writes that directory (six small JSON files).
* :func:`build_tiny_smolvla` builds a stock ``SmolVLAPolicy`` on it (~1 M parameters),
  with LeRobot's stock pre/post processors.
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
WORDS = [
    "reach",
    "pick",
    "up",
    "put",
    "the",
    "red",
    "cube",
    "on",
    "green",
    "pad",
    "lift",
    "place",
    "move",
    "to",
    "a",
    "an",
    "it",
    "and",
    "of",
    "in",
    "do",
    "this",
    "quickly",
    "slowly",
    "at",
    "high",
    "low",
    "height",
    "fast",
    "slow",
    "please",
    "robot",
    "arm",
    "gripper",
    "open",
    "close",
]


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
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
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
