"""The OpenVLA-OFT inference modules, copied from the original source so that the fixture
generator composes *their* code, not a re-derivation.

Source: moojink/openvla-oft @ 213c5ff8 (MIT License, Copyright (c) 2025 Moo Jin Kim,
Chelsea Finn, Percy Liang):

- ``prismatic/extern/hf/modeling_prismatic.py``: ``unpack_tuple``, ``_ls_new_forward``,
  ``ls_apply_patch``, ``PrismaticVisionBackbone``, ``PrismaticProjector``, and the
  sequence-construction logic of ``OpenVLAForActionPrediction.predict_action``
  (``_prepare_input_for_action_prediction``, ``_prepare_labels_for_action_prediction``,
  ``_process_action_masks``, ``_process_proprio_features``,
  ``_build_multimodal_attention``, ``_regression_or_discrete_prediction``,
  ``_unnormalize_actions``);
- ``prismatic/training/train_utils.py``: ``get_current_action_mask``,
  ``get_next_actions_mask``;
- ``prismatic/models/action_heads.py``: ``MLPResNetBlock``, ``MLPResNet``,
  ``L1RegressionActionHead``;
- ``prismatic/models/projectors.py``: ``ProprioProjector``;
- ``experiments/robot/openvla_utils.py``: ``normalize_proprio``.

Changes against the original, all marked ``# ecovla:``:

1. ``unpack_tuple`` also unpacks a *list*: timm >= 1.0 returns a list from
   ``get_intermediate_layers``: 0.9.10 returns a tuple, 1.0 a list. timm 1.0.31 is otherwise
   bit-identical to the pinned 0.9.10 for these two ViTs.
2. ``PrismaticVisionBackbone`` takes ``timm_model_args`` (the documented tiny-checkpoint
   extension: extra kwargs for ``timm.create_model``) and has no timm version gate.
3. The module-level constants of ``prismatic/vla/constants.py`` (ACTION_DIM,
   NUM_ACTIONS_CHUNK, ...) become arguments; the LIBERO values are the defaults.
4. The Llama special token 29871 ("▁") is an argument (``space_token_id``), since the
   tiny tokenizer has its own id for "▁".
5. The language model call: the forked transformers (moojink/transformers-openvla-oft
   bc339d9a) makes SDPA attention non-causal. Here transformers' stock ``LlamaModel``
   with ``attn_implementation="eager"`` gets an all-zero 4-D additive mask, which is the
   same bidirectional attention (docs/architectures.md).
"""

from functools import partial
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np
import timm
import torch
import torch.nn as nn
from timm.models.vision_transformer import LayerScale

# prismatic/vla/constants.py (LIBERO)
IGNORE_INDEX = -100
ACTION_TOKEN_BEGIN_IDX = 31743
STOP_INDEX = 2  # '</s>'
LIBERO_NUM_ACTIONS_CHUNK = 8
LIBERO_ACTION_DIM = 7
LIBERO_PROPRIO_DIM = 8


# === Utility Functions for Monkey-Patching ===
def unpack_tuple(fn: Callable[[Any], Tuple[Any]]) -> Callable[[Any], Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        result = fn(*args, **kwargs)
        # ecovla: timm >= 1.0 returns a list, 0.9.10 a tuple
        return result[0] if isinstance(result, (tuple, list)) else result

    return wrapper


def _ls_new_forward(self, x: torch.Tensor) -> torch.Tensor:
    return x.mul_(self.scale_factor) if self.inplace else x * self.scale_factor


def ls_apply_patch(ls_module: LayerScale):
    ls_module.scale_factor = nn.Parameter(ls_module.gamma.clone())
    ls_module.forward = _ls_new_forward.__get__(ls_module, LayerScale)
    del ls_module.gamma


class PrismaticVisionBackbone(nn.Module):
    def __init__(
        self,
        use_fused_vision_backbone: bool,
        image_sizes: List[int],
        timm_model_ids: List[str],
        timm_override_act_layers: List[Optional[str]],
        timm_model_args: Optional[Dict[str, Dict[str, Any]]] = None,  # ecovla: tiny extension
    ) -> None:
        super().__init__()
        self.use_fused_vision_backbone = use_fused_vision_backbone
        self.num_images_in_input = 1  # Default value, can be overridden later
        timm_model_args = timm_model_args or {}

        if len(timm_model_ids) > 2:
            raise ValueError("Prismatic models only support up to 2 (fused) vision backbones!")

        self.featurizer = self._create_featurizer(
            model_id=timm_model_ids[0],
            img_size=image_sizes[0],
            act_layer=timm_override_act_layers[0],
            extra=timm_model_args.get(timm_model_ids[0], {}),
        )
        self.embed_dim = self.featurizer.embed_dim

        if self.use_fused_vision_backbone:
            self.fused_featurizer = self._create_featurizer(
                model_id=timm_model_ids[1],
                img_size=image_sizes[1],
                act_layer=timm_override_act_layers[1],
                extra=timm_model_args.get(timm_model_ids[1], {}),
            )
            self.embed_dim += self.fused_featurizer.embed_dim

        self._patch_layer_scales()

    def _create_featurizer(self, model_id: str, img_size: int, act_layer: Optional[str], extra) -> nn.Module:
        # ecovla: `extra` (config.json "timm_model_args"[model_id]) holds every kwarg; when it is
        # empty this is exactly the upstream call.
        kwargs = dict(num_classes=0, img_size=img_size, act_layer=act_layer)
        kwargs.update(extra)
        featurizer = timm.create_model(model_id, pretrained=False, **kwargs)

        # Monkey-patch the forward function to extract the second-to-last layer features
        num_blocks = len(featurizer.blocks)
        featurizer.forward = unpack_tuple(partial(featurizer.get_intermediate_layers, n={num_blocks - 2}))

        return featurizer

    def _patch_layer_scales(self) -> None:
        for module in self.featurizer.modules():
            if isinstance(module, LayerScale):
                ls_apply_patch(module)
        if self.use_fused_vision_backbone:
            for module in self.fused_featurizer.modules():
                if isinstance(module, LayerScale):
                    ls_apply_patch(module)

    def get_num_patches(self) -> int:
        return self.featurizer.patch_embed.num_patches

    def get_num_images_in_input(self) -> int:
        return self.num_images_in_input

    def set_num_images_in_input(self, num_images_in_input: int) -> None:
        self.num_images_in_input = num_images_in_input

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        if self.num_images_in_input == 1:
            if not self.use_fused_vision_backbone:
                return self.featurizer(pixel_values)

            img, img_fused = torch.split(pixel_values, [3, 3], dim=1)
            patches, patches_fused = self.featurizer(img), self.fused_featurizer(img_fused)

            return torch.cat([patches, patches_fused], dim=2)

        else:
            assert self.use_fused_vision_backbone, "Multi-image inputs require using fused backbone!"

            images = torch.split(pixel_values, [6] * self.num_images_in_input, dim=1)

            all_patches = []
            for img in images:
                img_regular, img_fused = torch.split(img, [3, 3], dim=1)
                patches = self.featurizer(img_regular)
                patches_fused = self.fused_featurizer(img_fused)
                combined_patches = torch.cat([patches, patches_fused], dim=2)
                all_patches.append(combined_patches)

            return torch.cat(all_patches, dim=1)


class PrismaticProjector(nn.Module):
    def __init__(self, use_fused_vision_backbone: bool, vision_dim: int, llm_dim: int) -> None:
        super().__init__()
        self.use_fused_vision_backbone = use_fused_vision_backbone
        self.vision_dim, self.llm_dim = vision_dim, llm_dim

        if not self.use_fused_vision_backbone:
            self.fc1 = nn.Linear(self.vision_dim, self.llm_dim, bias=True)
            self.fc2 = nn.Linear(self.llm_dim, self.llm_dim, bias=True)
            self.act_fn1 = nn.GELU()
        else:
            initial_projection_dim = 4 * vision_dim
            self.fc1 = nn.Linear(self.vision_dim, initial_projection_dim, bias=True)
            self.fc2 = nn.Linear(initial_projection_dim, self.llm_dim, bias=True)
            self.fc3 = nn.Linear(self.llm_dim, self.llm_dim, bias=True)
            self.act_fn1 = nn.GELU()
            self.act_fn2 = nn.GELU()

    def forward(self, img_patches: torch.Tensor) -> torch.Tensor:
        if not self.use_fused_vision_backbone:
            projected_features = self.fc1(img_patches)
            projected_features = self.act_fn1(projected_features)
            projected_features = self.fc2(projected_features)
        else:
            projected_features = self.fc1(img_patches)
            projected_features = self.act_fn1(projected_features)
            projected_features = self.fc2(projected_features)
            projected_features = self.act_fn2(projected_features)
            projected_features = self.fc3(projected_features)

        return projected_features


# === prismatic/models/action_heads.py ===
class MLPResNetBlock(nn.Module):
    """One MLP ResNet block with a residual connection."""

    def __init__(self, dim):
        super().__init__()
        self.dim = dim
        self.ffn = nn.Sequential(
            nn.LayerNorm(dim),
            nn.Linear(dim, dim),
            nn.ReLU(),
        )

    def forward(self, x):
        identity = x
        x = self.ffn(x)
        x = x + identity
        return x


class MLPResNet(nn.Module):
    """MLP with residual connection blocks."""

    def __init__(self, num_blocks, input_dim, hidden_dim, output_dim):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList()
        for _ in range(num_blocks):
            self.mlp_resnet_blocks.append(MLPResNetBlock(dim=hidden_dim))
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x):
        x = self.layer_norm1(x)
        x = self.fc1(x)
        x = self.relu(x)
        for block in self.mlp_resnet_blocks:
            x = block(x)
        x = self.layer_norm2(x)
        x = self.fc2(x)
        return x


class L1RegressionActionHead(nn.Module):
    """Simple MLP-based action head that generates continuous actions via L1 regression."""

    def __init__(
        self,
        input_dim=4096,
        hidden_dim=4096,
        action_dim=LIBERO_ACTION_DIM,
        num_actions_chunk=LIBERO_NUM_ACTIONS_CHUNK,  # ecovla: was the module constant
    ):
        super().__init__()
        self.action_dim = action_dim
        self.num_actions_chunk = num_actions_chunk
        self.model = MLPResNet(
            num_blocks=2, input_dim=input_dim * action_dim, hidden_dim=hidden_dim, output_dim=action_dim
        )

    def predict_action(self, actions_hidden_states):
        batch_size = actions_hidden_states.shape[0]
        rearranged_actions_hidden_states = actions_hidden_states.reshape(batch_size, self.num_actions_chunk, -1)
        action = self.model(rearranged_actions_hidden_states)
        return action


# === prismatic/models/projectors.py ===
class ProprioProjector(nn.Module):
    """Projects proprio state inputs into the LLM's embedding space."""

    def __init__(self, llm_dim: int, proprio_dim: int) -> None:
        super().__init__()
        self.llm_dim = llm_dim
        self.proprio_dim = proprio_dim

        self.fc1 = nn.Linear(self.proprio_dim, self.llm_dim, bias=True)
        self.fc2 = nn.Linear(self.llm_dim, self.llm_dim, bias=True)
        self.act_fn1 = nn.GELU()

    def forward(self, proprio: torch.Tensor = None) -> torch.Tensor:
        projected_features = self.fc1(proprio)
        projected_features = self.act_fn1(projected_features)
        projected_features = self.fc2(projected_features)
        return projected_features


# === prismatic/training/train_utils.py ===
def get_current_action_mask(token_ids, action_dim=LIBERO_ACTION_DIM):
    newline_positions = token_ids != IGNORE_INDEX
    cumsum = torch.cumsum(newline_positions, dim=1)
    mask = (1 <= cumsum) & (cumsum <= action_dim)
    action_tokens_only_mask = token_ids > ACTION_TOKEN_BEGIN_IDX
    mask = action_tokens_only_mask * mask
    return mask


def get_next_actions_mask(token_ids, action_dim=LIBERO_ACTION_DIM):
    newline_positions = token_ids != IGNORE_INDEX
    cumsum = torch.cumsum(newline_positions, dim=1)
    mask = cumsum > action_dim
    action_tokens_only_mask = token_ids > ACTION_TOKEN_BEGIN_IDX
    mask = action_tokens_only_mask * mask
    return mask


# === experiments/robot/openvla_utils.py (BOUNDS_Q99, the LIBERO normalisation) ===
def normalize_proprio(proprio: np.ndarray, norm_stats: Dict[str, Any]) -> np.ndarray:
    mask = norm_stats.get("mask", np.ones_like(norm_stats["q01"], dtype=bool))
    proprio_high, proprio_low = np.array(norm_stats["q99"]), np.array(norm_stats["q01"])
    normalized_proprio = np.clip(
        np.where(
            mask,
            2 * (proprio - proprio_low) / (proprio_high - proprio_low + 1e-8) - 1,
            proprio,
        ),
        a_min=-1.0,
        a_max=1.0,
    )
    return normalized_proprio


def unnormalize_actions(normalized_actions, action_norm_stats):
    """OpenVLAForActionPrediction._unnormalize_actions, BOUNDS_Q99 branch."""
    mask = action_norm_stats.get("mask", np.ones_like(action_norm_stats["q01"], dtype=bool))
    action_high, action_low = np.array(action_norm_stats["q99"]), np.array(action_norm_stats["q01"])
    actions = np.where(
        mask,
        0.5 * (normalized_actions + 1) * (action_high - action_low + 1e-8) + action_low,
        normalized_actions,
    )
    return actions


# === OpenVLAForActionPrediction.predict_action, L1-regression path ===
def predict_action(
    *,
    input_ids: torch.Tensor,  # (1, n) from the tokenizer, BOS first
    attention_mask: torch.Tensor,  # (1, n) ones
    pixel_values: torch.Tensor,  # (1, 6 * n_img, 224, 224)
    proprio: np.ndarray,  # normalised proprio
    vision_backbone: PrismaticVisionBackbone,
    projector: PrismaticProjector,
    language_model: nn.Module,  # transformers LlamaForCausalLM
    proprio_projector: ProprioProjector,
    action_head: L1RegressionActionHead,
    action_norm_stats: Dict[str, Any],
    space_token_id: int,  # ecovla: Llama 29871
    action_dim: int = LIBERO_ACTION_DIM,
    num_actions_chunk: int = LIBERO_NUM_ACTIONS_CHUNK,
    bidirectional: bool = True,  # ecovla: False only for the self-check
    zero_action_embeddings: bool = True,  # ecovla: False only for the self-check
    shift: int = 0,  # ecovla: non-zero only for the self-check
    with_proprio: bool = True,  # ecovla: False only for the self-check
    append_space: bool = True,  # ecovla: False only for the self-check
    trace: Optional[Dict[str, torch.Tensor]] = None,
):
    if append_space and not torch.all(input_ids[:, -1] == space_token_id):
        input_ids = torch.cat(
            (input_ids, torch.unsqueeze(torch.Tensor([space_token_id]).long(), dim=0).to(input_ids.device)), dim=1
        )
    if trace is not None:
        trace["tokens.ids"] = input_ids[0].clone()

    labels = input_ids.clone()
    labels[:] = IGNORE_INDEX
    NUM_PROMPT_TOKENS = input_ids.shape[-1] - 1

    # _prepare_input_for_action_prediction
    placeholder_action_token_ids = (
        torch.ones((input_ids.shape[0], action_dim * num_actions_chunk)).to(input_ids.device).to(input_ids.dtype)
    )
    input_ids = torch.cat([input_ids, placeholder_action_token_ids], dim=-1)
    stop_token_id = torch.ones((input_ids.shape[0], 1)).to(input_ids.device).to(input_ids.dtype) * STOP_INDEX
    input_ids = torch.cat([input_ids, stop_token_id], dim=-1)
    mask_extension = (
        torch.ones((attention_mask.shape[0], input_ids.shape[-1] - attention_mask.shape[-1]))
        .to(attention_mask.device)
        .to(attention_mask.dtype)
    )
    attention_mask = torch.cat([attention_mask, mask_extension], dim=-1)

    # _prepare_labels_for_action_prediction
    ARBITRARY_ACTION_TOKEN_IDX = ACTION_TOKEN_BEGIN_IDX + 1
    labels_extension = (
        torch.ones((labels.shape[0], input_ids.shape[-1] - labels.shape[-1])).to(labels.device).to(labels.dtype)
        * ARBITRARY_ACTION_TOKEN_IDX
    )
    labels = torch.cat([labels, labels_extension], dim=-1)
    labels[:, -1] = STOP_INDEX

    input_embeddings = language_model.get_input_embeddings()(input_ids)
    # _process_action_masks
    all_actions_mask = get_current_action_mask(labels, action_dim) | get_next_actions_mask(labels, action_dim)

    # _process_vision_features
    patch_features = vision_backbone(pixel_values)
    projected_patch_embeddings = projector(patch_features)
    if trace is not None:
        trace["vision.features"] = patch_features[0].clone()
        trace["projector.out"] = projected_patch_embeddings[0].clone()

    # _process_proprio_features
    if with_proprio:
        proprio = torch.Tensor(proprio).to(projected_patch_embeddings.device, dtype=projected_patch_embeddings.dtype)
        proprio = proprio.reshape(projected_patch_embeddings.shape[0], -1)
        proprio_features = proprio_projector(proprio).unsqueeze(dim=1)
        projected_patch_embeddings = torch.cat((projected_patch_embeddings, proprio_features), dim=1)

    NUM_PATCHES = vision_backbone.get_num_patches() * vision_backbone.get_num_images_in_input()
    if with_proprio:
        NUM_PATCHES += 1

    # _regression_or_discrete_prediction
    all_actions_mask = all_actions_mask.unsqueeze(-1)
    if zero_action_embeddings:
        input_embeddings = input_embeddings * ~all_actions_mask

    # _build_multimodal_attention
    multimodal_embeddings = torch.cat(
        [input_embeddings[:, :1, :], projected_patch_embeddings, input_embeddings[:, 1:, :]], dim=1
    )
    S = multimodal_embeddings.shape[1]
    # ecovla: bidirectional attention = all-zero additive 4-D mask on the eager path
    mask4d = torch.zeros((1, 1, S, S), dtype=multimodal_embeddings.dtype) if bidirectional else None

    language_model_output = language_model.model(
        input_ids=None,
        attention_mask=mask4d,
        position_ids=None,
        inputs_embeds=multimodal_embeddings,
        use_cache=False,
        output_hidden_states=True,
        return_dict=True,
    )
    last_hidden_states = language_model_output.hidden_states[-1]
    assert torch.equal(last_hidden_states, language_model_output.last_hidden_state)
    start = NUM_PATCHES + NUM_PROMPT_TOKENS + shift
    actions_hidden_states = last_hidden_states[:, start : start + action_dim * num_actions_chunk, :]

    head_input = actions_hidden_states.reshape(1, num_actions_chunk, -1)
    normalized_actions = action_head.predict_action(actions_hidden_states)
    normalized_actions = normalized_actions.reshape(num_actions_chunk, action_dim)
    if trace is not None:
        trace["llm.hidden_last"] = last_hidden_states[0].clone()
        trace["head.input"] = head_input[0].clone()
        trace["actions.normalized"] = normalized_actions.clone()
        trace["num_patches"] = NUM_PATCHES
        trace["num_prompt_tokens"] = NUM_PROMPT_TOKENS
        trace["seq_len"] = S
    normalized_actions_np = normalized_actions.float().cpu().detach().numpy()
    actions = unnormalize_actions(normalized_actions_np, action_norm_stats)
    return actions, normalized_actions
