"""Test-only: a tiny pi0.5 action expert (moved out of ``steermap_export.lerobot.tiny``).

:func:`build_tiny_pi05_model` builds the pi0.5 module tree that the pi0.5 adapter hooks
(``model.paligemma_with_expert.gemma_expert.model.layers``), made of LeRobot's own
``PiGemmaForCausalLM`` (adaRMS decoder layers), with a tiny Gemma config. pi0.5 itself cannot be
built tiny through ``PI05Config`` (its Gemma variants and vocabulary are hard-coded), so the
surrounding ``PI05Pytorch`` is assembled without its ``__init__`` and runs LeRobot's real
``denoise_step``. This is scaffolding for the adapter tests, not a user-facing policy.
"""

from __future__ import annotations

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
            lambda x_t, t: model.denoise_step(prefix_pad_masks=masks, past_key_values=cache, x_t=x_t, timestep=t),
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
                hidden=hidden,
                layers=layers,
                chunk_size=chunk_size,
                max_action_dim=max_action_dim,
                num_steps=num_steps,
                seed=seed,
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
