"""CogACT's diffusion action model (the DiT), written for the fixture generator.

Written from the definitions in microsoft/CogACT @ b174a1b8 (MIT License, Copyright (c)
Microsoft Corporation), ``action_model/models.py`` and ``action_model/action_model.py``.
The module and attribute names, their registration order and the op order of every
forward are upstream's, so the ``state_dict`` keys (and their order) are the ones a real
``CogACT-*.pt`` holds under ``model["action_model"]``, and the float32 results are the
ones upstream's code gives. ``tools/make_cogact_fixture.py --upstream <CogACT checkout>``
checks both against upstream's own classes.

The attention and MLP of a block are timm's real ``Attention`` and ``Mlp`` classes, as
upstream imports them (``from timm.models.vision_transformer import Attention, Mlp``).

Differences from upstream, all marked ``# ecovla:``:

1. ``LabelEmbedder.uncondition`` has shape ``(1, in_size)`` (the LLM width). Upstream
   hard-codes ``conditions_shape=(1, 1, 4096)`` and so creates ``(1, 4096)`` whatever
   ``token_size`` is (architecture reference §7.29); for the real 4096-wide Llama-2 both
   are the same.
2. No weight initialisation (``initialize_weights``): the generator sets every tensor.
3. Switches for the self-check's deliberate mistakes (all off by default):
   ``TimestepEmbedder.sin_first``, ``DiT.cfg_swap``; and an optional ``DiT.trace`` list
   into which ``forward_with_cfg`` appends ``(cond_eps, uncond_eps, guided_eps)``.
4. ``TimestepEmbedder.timestep_embedding`` builds the sinusoid in float32 as upstream
   does, except when the MLP is float64 (only the generator's float64 re-run, which
   estimates the float32 round-off): then it works in float64.
"""

import math

import torch
import torch.nn as nn
from timm.models.vision_transformer import Attention, Mlp


class TimestepEmbedder(nn.Module):
    """Embeds scalar timesteps into vector representations."""

    def __init__(self, hidden_size, frequency_embedding_size=256):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(frequency_embedding_size, hidden_size, bias=True),
            nn.SiLU(),
            nn.Linear(hidden_size, hidden_size, bias=True),
        )
        self.frequency_embedding_size = frequency_embedding_size
        self.sin_first = False  # ecovla: self-check switch ([sin, cos] instead of [cos, sin])

    @staticmethod
    def timestep_embedding(t, dim, max_period=10000, sin_first=False, dtype=torch.float32):
        # GLIDE's sinusoid: freqs_i = exp(-ln(max_period) * i / half), i = 0..half-1, [cos | sin].
        half = dim // 2
        freqs = torch.exp(
            -math.log(max_period) * torch.arange(start=0, end=half, dtype=dtype) / half
        ).to(device=t.device)
        args = t[:, None].to(dtype) * freqs[None]
        if sin_first:  # ecovla: the deliberate mistake
            embedding = torch.cat([torch.sin(args), torch.cos(args)], dim=-1)
        else:
            embedding = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
        if dim % 2:
            embedding = torch.cat([embedding, torch.zeros_like(embedding[:, :1])], dim=-1)
        return embedding

    def forward(self, t):
        mlp_dtype = next(self.mlp.parameters()).dtype
        # ecovla: float32 as upstream, float64 only in the float64 re-run
        emb_dtype = torch.float64 if mlp_dtype == torch.float64 else torch.float32
        t_freq = self.timestep_embedding(t, self.frequency_embedding_size, sin_first=self.sin_first,
                                         dtype=emb_dtype).to(mlp_dtype)
        return self.mlp(t_freq)


class LabelEmbedder(nn.Module):
    """Embeds the cognition feature; holds the learned `uncondition` of classifier-free guidance."""

    def __init__(self, in_size, hidden_size, dropout_prob=0.1):
        super().__init__()
        self.linear = nn.Linear(in_size, hidden_size)
        self.dropout_prob = dropout_prob
        if dropout_prob > 0:
            # ecovla: upstream's shape is conditions_shape[1:] = (1, 4096), hard-coded
            self.uncondition = nn.Parameter(torch.empty(1, in_size))

    def forward(self, conditions, train, force_drop_ids=None):
        # Inference path only: no token dropout in eval mode and without force_drop_ids.
        assert not train and force_drop_ids is None
        return self.linear(conditions)


class ActionEmbedder(nn.Module):
    def __init__(self, action_size, hidden_size):
        super().__init__()
        self.linear = nn.Linear(action_size, hidden_size)

    def forward(self, x):
        return self.linear(x)


class HistoryEmbedder(nn.Module):
    """Present in every checkpoint, never used (past_action_window_size must be 0)."""

    def __init__(self, action_size, hidden_size):
        super().__init__()
        self.linear = nn.Linear(action_size, hidden_size)

    def forward(self, x):
        return self.linear(x)


class DiTBlock(nn.Module):
    """x + attn(LN(x)); x + mlp(LN(x)); LayerNorms without parameters, tanh GELU in the MLP."""

    def __init__(self, hidden_size, num_heads, mlp_ratio=4.0, **block_kwargs):
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(hidden_size, num_heads=num_heads, qkv_bias=True, **block_kwargs)
        self.norm2 = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6)
        mlp_hidden_dim = int(hidden_size * mlp_ratio)
        approx_gelu = lambda: nn.GELU(approximate="tanh")  # noqa: E731  (upstream's own lambda)
        self.mlp = Mlp(in_features=hidden_size, hidden_features=mlp_hidden_dim, act_layer=approx_gelu, drop=0)

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        x = x + self.mlp(self.norm2(x))
        return x


class FinalLayer(nn.Module):
    def __init__(self, hidden_size, out_channels):
        super().__init__()
        self.norm_final = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(hidden_size, out_channels, bias=True)

    def forward(self, x):
        return self.linear(self.norm_final(x))


class DiT(nn.Module):
    """Diffusion model with a Transformer backbone; one prepended condition token, no adaLN."""

    def __init__(
        self,
        in_channels=7,
        hidden_size=1152,
        depth=28,
        num_heads=16,
        mlp_ratio=4.0,
        class_dropout_prob=0.1,
        token_size=4096,
        future_action_window_size=1,
        past_action_window_size=0,
        learn_sigma=False,
    ):
        super().__init__()
        assert past_action_window_size == 0, "Error: action_history is not used now"
        self.learn_sigma = learn_sigma
        self.in_channels = in_channels
        self.out_channels = in_channels * 2 if learn_sigma else in_channels
        self.class_dropout_prob = class_dropout_prob
        self.num_heads = num_heads
        self.past_action_window_size = past_action_window_size
        self.future_action_window_size = future_action_window_size

        # Registration order = state_dict order (positional_embedding, a direct parameter,
        # comes first in the state_dict, then the children in this order).
        self.history_embedder = HistoryEmbedder(action_size=in_channels, hidden_size=hidden_size)
        self.x_embedder = ActionEmbedder(action_size=in_channels, hidden_size=hidden_size)
        self.t_embedder = TimestepEmbedder(hidden_size)
        self.z_embedder = LabelEmbedder(in_size=token_size, hidden_size=hidden_size, dropout_prob=class_dropout_prob)
        # +2: one for the condition token, one for the current action
        self.positional_embedding = nn.Parameter(
            torch.zeros(future_action_window_size + past_action_window_size + 2, hidden_size))
        self.blocks = nn.ModuleList([DiTBlock(hidden_size, num_heads, mlp_ratio=mlp_ratio) for _ in range(depth)])
        self.final_layer = FinalLayer(hidden_size, self.out_channels)
        self.cfg_swap = False  # ecovla: self-check switch (halves of the CFG batch swapped)
        self.trace = None  # ecovla: list receiving (cond_eps, uncond_eps, guided_eps) per call

    def forward(self, x, t, z):
        x = self.x_embedder(x)  # (N, T, D)
        t = self.t_embedder(t)  # (N, D)
        z = self.z_embedder(z, self.training)  # (N, 1, D)
        c = t.unsqueeze(1) + z  # (N, 1, D)
        x = torch.cat((c, x), dim=1)  # (N, T+1, D)
        x = x + self.positional_embedding  # (N, T+1, D)
        for block in self.blocks:
            x = block(x)
        x = self.final_layer(x)  # (N, T+1, out_channels)
        return x[:, 1:, :]

    def forward_with_cfg(self, x, t, z, cfg_scale):
        half = x[: len(x) // 2]
        combined = torch.cat([half, half], dim=0).to(next(self.x_embedder.parameters()).dtype)
        model_out = self.forward(combined, t, z)
        eps, rest = model_out[:, :, : self.in_channels], model_out[:, :, self.in_channels:]
        cond_eps, uncond_eps = torch.split(eps, len(eps) // 2, dim=0)
        if self.cfg_swap:  # ecovla: the deliberate mistake
            cond_eps, uncond_eps = uncond_eps, cond_eps
        half_eps = uncond_eps + cfg_scale * (cond_eps - uncond_eps)
        if self.trace is not None:
            self.trace.append((cond_eps.clone(), uncond_eps.clone(), half_eps.clone()))
        eps = torch.cat([half_eps, half_eps], dim=0)
        return torch.cat([eps, rest], dim=2)


# Upstream's sizes (action_model/action_model.py: DiT_S / DiT_B / DiT_L). mlp_ratio is 4 for all.
DIT_SIZES = {
    "DiT-S": dict(depth=6, hidden_size=384, num_heads=4),
    "DiT-B": dict(depth=12, hidden_size=768, num_heads=12),
    "DiT-L": dict(depth=24, hidden_size=1024, num_heads=16),
}


class ActionModel(nn.Module):
    """The `action_model` of CogACT: only `net` (the DiT) has weights; the diffusion schedules
    are plain arrays (``cogact_reference.diffusion``)."""

    def __init__(self, token_size, in_channels, future_action_window_size, past_action_window_size,
                 depth, hidden_size, num_heads, mlp_ratio=4.0):
        super().__init__()
        self.in_channels = in_channels
        self.past_action_window_size = past_action_window_size
        self.future_action_window_size = future_action_window_size
        self.net = DiT(depth=depth, hidden_size=hidden_size, num_heads=num_heads, mlp_ratio=mlp_ratio,
                       token_size=token_size, in_channels=in_channels, class_dropout_prob=0.1,
                       learn_sigma=False, future_action_window_size=future_action_window_size,
                       past_action_window_size=past_action_window_size)
