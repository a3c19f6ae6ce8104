"""The native-Prismatic VLM side of CogACT and CogACT's inference steps, for the fixture generator.

Written from:

- arnoldland/openvla @ 5603207 (the prismatic fork CogACT installs; MIT License,
  Copyright (c) 2024 Moo Jin Kim, Karl Pertsch, Siddharth Karamcheti):
  ``prismatic/models/backbones/vision/dinosiglip_vit.py`` (``DinoSigLIPViTBackbone``: the
  two featurizers, the ``get_intermediate_layers(n={depth-2})`` readout, the
  ``resize-naive`` image transform built from timm's data config),
  ``prismatic/util/nn_utils.py`` (``FusedMLPProjector``),
  ``prismatic/models/backbones/llm/llama2.py`` + ``base_llm.py`` (``llm`` =
  ``LlamaForCausalLM``, ``<PAD>`` added, embeddings resized to a multiple of 64),
  ``prismatic/models/backbones/llm/prompting/base_prompter.py`` (``PurePromptBuilder``),
  ``prismatic/models/vlms/prismatic.py`` (``PrismaticVLM.forward``: patches after BOS);
- microsoft/CogACT @ b174a1b8 (MIT License, Copyright (c) Microsoft Corporation):
  ``vla/cogactvla.py`` (``CogACT.predict_action``), ``sim_cogact/adaptive_ensemble.py``
  (``AdaptiveEnsembler``).

The containers below have the attribute names of the real modules, so their
``state_dict`` keys are the ones under ``model["vision_backbone"]``, ``model["projector"]``
and ``model["llm_backbone"]`` of a real ``CogACT-*.pt``.

Differences from upstream, all marked ``# ecovla:``:

1. timm 1.0.x: ``get_intermediate_layers`` returns a list (0.9.10: a tuple); the readout
   takes element 0 of either. timm 1.0.31 gives the same keys and outputs for these ViTs
   (architecture reference §7.4).
2. The featurizers are built from ``timm_model_args`` (the tiny checkpoint's documented
   extension) with ``pretrained=False``, and the readout is called explicitly instead of
   by monkey-patching ``forward`` (same function, same arguments).
3. ``predict_action`` is the part of ``CogACT.predict_action`` after tokenisation,
   unrolled: ``generate(max_new_tokens=1, output_hidden_states=True)`` is one forward of
   the prompt through ``PrismaticVLM.forward`` with an all-ones attention mask (causal
   attention), so the LLM is called once, directly. The noise is an argument (upstream
   draws it from the global RNG), the special token 29871 ("▁") is an argument, and the
   self-check's deliberate mistakes are switches (``variant``), all off by default.
"""

import numpy as np
import timm
import timm.data
import torch
import torch.nn as nn
from torchvision.transforms import Compose, Resize

from . import diffusion as dfn


# ------------------------------------------------------------------ vision
class DinoSigLIPViTBackbone(nn.Module):
    """``dino_featurizer`` / ``siglip_featurizer``: timm VisionTransformers, read out at block depth-2."""

    def __init__(self, dino_id, siglip_id, timm_model_args, default_image_size=224):
        super().__init__()
        self.default_image_size = default_image_size
        # upstream: timm.create_model(id, pretrained=True, num_classes=0, img_size=224)
        self.dino_featurizer = timm.create_model(dino_id, pretrained=False, **timm_model_args[dino_id])
        self.dino_featurizer.eval()
        self.siglip_featurizer = timm.create_model(siglip_id, pretrained=False, **timm_model_args[siglip_id])
        self.siglip_featurizer.eval()
        # ecovla: self-check switches: readout block offset from the end and the final norm
        self.readout_from_end = {"dino": 2, "siglip": 2}
        self.readout_norm = False
        self.siglip_first = False
        self.image_transform = self._build_image_transform()

    def _build_image_transform(self):
        """``DinoSigLIPViTBackbone.__init__``, image_resize_strategy ``resize-naive``."""
        size = self.default_image_size
        dino_cfg = timm.data.resolve_model_data_config(self.dino_featurizer)
        dino_cfg["input_size"] = (3, size, size)
        siglip_cfg = timm.data.resolve_model_data_config(self.siglip_featurizer)
        siglip_cfg["input_size"] = (3, size, size)
        default_dino = timm.data.create_transform(**dino_cfg, is_training=False)
        default_siglip = timm.data.create_transform(**siglip_cfg, is_training=False)
        assert isinstance(default_siglip, Compose) and isinstance(default_siglip.transforms[0], Resize)
        default_siglip = Compose([Resize(size, interpolation=default_siglip.transforms[0].interpolation),
                                  *default_siglip.transforms[1:]])
        assert isinstance(default_dino, Compose) and isinstance(default_dino.transforms[0], Resize)
        target = (size, size)
        dino_t = Compose([Resize(target, interpolation=default_dino.transforms[0].interpolation),
                          *default_dino.transforms[1:]])
        siglip_t = Compose([Resize(target, interpolation=default_siglip.transforms[0].interpolation),
                            *default_siglip.transforms[1:]])
        # for the self-check: the "resize-crop" strategy (timm's default eval transforms)
        self.resize_crop_transform = (default_dino, default_siglip)
        self.data_cfgs = (dino_cfg, siglip_cfg)
        return lambda img: {"dino": dino_t(img), "siglip": siglip_t(img)}

    def _readout(self, featurizer, x, from_end):
        out = featurizer.get_intermediate_layers(x, n={len(featurizer.blocks) - from_end}, norm=self.readout_norm)
        return out[0] if isinstance(out, (tuple, list)) else out  # ecovla: list in timm >= 1.0

    def forward(self, pixel_values):
        dino_patches = self._readout(self.dino_featurizer, pixel_values["dino"], self.readout_from_end["dino"])
        siglip_patches = self._readout(self.siglip_featurizer, pixel_values["siglip"], self.readout_from_end["siglip"])
        if self.siglip_first:  # ecovla: the deliberate mistake
            return torch.cat([siglip_patches, dino_patches], dim=2)
        return torch.cat([dino_patches, siglip_patches], dim=2)

    @property
    def embed_dim(self):
        return self.dino_featurizer.embed_dim + self.siglip_featurizer.embed_dim

    @property
    def num_patches(self):
        assert self.dino_featurizer.patch_embed.num_patches == self.siglip_featurizer.patch_embed.num_patches
        return self.dino_featurizer.patch_embed.num_patches


class FusedMLPProjector(nn.Module):
    def __init__(self, fused_vision_dim, llm_dim):
        super().__init__()
        self.initial_projection_dim = fused_vision_dim * 4
        self.projector = nn.Sequential(
            nn.Linear(fused_vision_dim, self.initial_projection_dim, bias=True),
            nn.GELU(),
            nn.Linear(self.initial_projection_dim, llm_dim, bias=True),
            nn.GELU(),
            nn.Linear(llm_dim, llm_dim, bias=True),
        )

    def forward(self, fused_img_patches):
        return self.projector(fused_img_patches)


class LLaMa2LLMBackbone(nn.Module):
    """Holds ``llm`` (transformers ``LlamaForCausalLM``), as ``HFCausalLLMBackbone`` does."""

    def __init__(self, llm):
        super().__init__()
        self.llm = llm


# ------------------------------------------------------------------ prompt
class PurePromptBuilder:
    def __init__(self):
        self.bos, self.eos = "<s>", "</s>"
        self.wrap_human = lambda msg: f"In: {msg}\nOut: "
        self.prompt, self.turn_count = "", 0

    def add_turn(self, role, message):
        assert role == "human" and self.turn_count == 0
        message = message.replace("<image>", "").strip()
        self.prompt += self.wrap_human(message)
        self.turn_count += 1

    def get_prompt(self):
        return self.prompt.removeprefix(self.bos).rstrip()


def build_prompt(instruction, lower=True):
    pb = PurePromptBuilder()
    task = instruction.lower() if lower else instruction
    pb.add_turn(role="human", message=f"What action should the robot take to {task}?")
    return pb.get_prompt()


# ------------------------------------------------------------------ predict_action
def unnormalize(normalized_actions, action_norm_stats, use_mask=True, eps=0.0):
    """The tail of ``predict_action``: clip, binarise the gripper, un-normalise with q01/q99.
    ``normalized_actions`` is the numpy sample (float32 upstream). Returns (actions, clipped)."""
    mask = action_norm_stats.get("mask", np.ones_like(action_norm_stats["q01"], dtype=bool))
    if not use_mask:  # ecovla: the deliberate mistake
        mask = np.ones_like(action_norm_stats["q01"], dtype=bool)
    action_high, action_low = np.array(action_norm_stats["q99"]), np.array(action_norm_stats["q01"])
    normalized_actions = np.clip(normalized_actions, -1, 1)
    normalized_actions[:, 6] = np.where(normalized_actions[:, 6] < 0.5, 0, 1)
    if eps:  # ecovla: OFT's "+ 1e-8" (informational self-check)
        actions = np.where(mask, 0.5 * (normalized_actions + 1) * (action_high - action_low + eps) + action_low,
                           normalized_actions)
    else:
        actions = np.where(mask, 0.5 * (normalized_actions + 1) * (action_high - action_low) + action_low,
                           normalized_actions)
    return actions, normalized_actions


def predict_action(*, input_ids, pixel_values, vision_backbone, projector, llm_backbone, action_model,
                   schedule, noise, action_norm_stats, space_token_id, cfg_scale=1.5, variant=None, trace=None):
    """``CogACT.predict_action(image, instruction, unnorm_key, cfg_scale=1.5, use_ddim=True,
    num_ddim_steps=10)`` from the tokenised prompt on.

    input_ids: (1, n) from the tokenizer (BOS first), WITHOUT the [▁, </s>] suffix.
    pixel_values: {"dino": (1,3,224,224), "siglip": (1,3,224,224)}.
    noise: (1, T, 7), the x_T that upstream draws with torch.randn.
    """
    v = variant or {}
    # append the special empty token (29871 = "▁") and the cognition token (2 = "</s>")
    if not v.get("no_suffix"):
        input_ids = torch.cat((input_ids, torch.unsqueeze(torch.Tensor([space_token_id, 2]).long(), dim=0)), dim=1)
    if trace is not None:
        trace["tokens.ids"] = input_ids[0].clone()

    llm = llm_backbone.llm
    # PrismaticVLM.forward (via generate): vision, projector, patches inserted after BOS
    patch_features = vision_backbone(pixel_values)
    projected_patch_embeddings = projector(patch_features)
    input_embeddings = llm.get_input_embeddings()(input_ids)
    if v.get("patches_first"):  # ecovla: the deliberate mistake
        multimodal_embeddings = torch.cat([projected_patch_embeddings, input_embeddings], dim=1)
    else:
        multimodal_embeddings = torch.cat(
            [input_embeddings[:, :1, :], projected_patch_embeddings, input_embeddings[:, 1:, :]], dim=1)
    S = multimodal_embeddings.shape[1]
    if v.get("bidirectional"):  # ecovla: the deliberate mistake (all-zero additive 4-D mask)
        attention_mask = torch.zeros((1, 1, S, S), dtype=multimodal_embeddings.dtype)
    else:  # what generate passes: all ones -> the standard causal mask
        attention_mask = torch.ones((1, S), dtype=torch.long)
    out = llm.model(inputs_embeds=multimodal_embeddings, attention_mask=attention_mask, position_ids=None,
                    use_cache=False, output_hidden_states=True, return_dict=True)
    last_hidden = out.hidden_states[-1]
    assert torch.equal(last_hidden, out.last_hidden_state)

    # cognition feature = output.hidden_states[0][-1][:, -1, :]
    pos = -2 if v.get("cognition_before_last") else -1
    cognition_features = last_hidden[:, pos, :]
    assert cognition_features.shape == (1, llm.config.hidden_size)
    net = action_model.net
    model_dtype = next(net.parameters()).dtype
    cognition_features = cognition_features.unsqueeze(1).to(model_dtype)  # [B, 1, D]
    if v.get("uncondition_as_cognition"):  # ecovla: how much the cognition matters (DiT statistics)
        cognition_features = net.z_embedder.uncondition.unsqueeze(0).to(model_dtype)

    noise = noise.to(model_dtype)
    if trace is not None:
        trace["vision.features"] = patch_features[0].clone()
        trace["projector.out"] = projected_patch_embeddings[0].clone()
        trace["llm.hidden_last"] = last_hidden[0].clone()
        trace["cognition"] = cognition_features[0].clone()
        trace["noise"] = noise[0].clone()
        trace["seq_len"] = S

    using_cfg = cfg_scale > 1.0 and not v.get("no_cfg")
    if using_cfg:
        noise = torch.cat([noise, noise], 0)
        uncondition = net.z_embedder.uncondition.unsqueeze(0).expand(1, 1, -1)  # [B, 1, D]
        z = torch.cat([cognition_features, uncondition], 0)
        model_kwargs = dict(z=z, cfg_scale=cfg_scale)
        sample_fn = net.forward_with_cfg
    else:
        model_kwargs = dict(z=cognition_features)
        sample_fn = net.forward

    if v.get("spaced_timesteps"):  # ecovla: the deliberate mistake (the model gets 9..0, not 90..0)
        sched = dfn.SpacedSchedule(set(range(schedule.num_timesteps)), schedule.betas)
    else:
        sched = schedule
    net.trace = []
    xs = [noise]
    for x in dfn.ddim_sample_loop_progressive(sample_fn, sched, noise, model_kwargs, eta=0.0,
                                              sqrt=v.get("sqrt", "ieee"), rederive_eps=not v.get("eps_direct")):
        xs.append(x)
    cfg_trace, net.trace = net.trace, None
    samples = xs[-1]
    if using_cfg:
        samples, _ = samples.chunk(2, dim=0)
    raw = samples[0]
    if trace is not None:
        trace["ddim.x"] = torch.stack([x[0] for x in xs])
        trace["actions.raw"] = raw.clone()
        if using_cfg:
            c, u, g = cfg_trace[0]
            trace["dit.eps_cond.first"], trace["dit.eps_uncond.first"], trace["dit.eps.first"] = c[0], u[0], g[0]
        else:
            trace["dit.eps_cond.first"] = trace["dit.eps_uncond.first"] = trace["dit.eps.first"] = None

    normalized_actions = raw.cpu().numpy()  # float32 upstream (float64 in the float64 re-run)
    actions, normalized_actions = unnormalize(normalized_actions, action_norm_stats,
                                              use_mask=not v.get("unnorm_no_mask"), eps=v.get("unnorm_eps", 0.0))
    if v.get("no_gripper_binarize"):  # ecovla: the deliberate mistake
        na = np.clip(raw.cpu().numpy(), -1, 1)
        mask = np.array(action_norm_stats["mask"])
        hi, lo = np.array(action_norm_stats["q99"]), np.array(action_norm_stats["q01"])
        actions, normalized_actions = np.where(mask, 0.5 * (na + 1) * (hi - lo) + lo, na), na
    if trace is not None:
        trace["actions.normalized"] = torch.from_numpy(np.array(normalized_actions))
        trace["actions"] = torch.from_numpy(np.array(actions))
    return actions, normalized_actions


# ------------------------------------------------------------------ adaptive ensemble
class AdaptiveEnsembler:
    """``sim_cogact/adaptive_ensemble.py``, numpy, op for op."""

    def __init__(self, pred_action_horizon, adaptive_ensemble_alpha=0.0):
        from collections import deque
        self.pred_action_horizon = pred_action_horizon
        self.action_history = deque(maxlen=self.pred_action_horizon)
        self.adaptive_ensemble_alpha = adaptive_ensemble_alpha

    def ensemble_action(self, cur_action):
        self.action_history.append(cur_action)
        num_actions = len(self.action_history)
        if cur_action.ndim == 1:
            curr_act_preds = np.stack(self.action_history)
        else:
            curr_act_preds = np.stack(
                [pred_actions[i] for (i, pred_actions) in zip(range(num_actions - 1, -1, -1), self.action_history)])
        # cosine similarity between the current prediction and all previous predictions
        ref = curr_act_preds[num_actions - 1, :]
        previous_pred = curr_act_preds
        dot_product = np.sum(previous_pred * ref, axis=1)
        norm_previous_pred = np.linalg.norm(previous_pred, axis=1)
        norm_ref = np.linalg.norm(ref)
        cos_similarity = dot_product / (norm_previous_pred * norm_ref + 1e-7)
        weights = np.exp(self.adaptive_ensemble_alpha * cos_similarity)
        weights = weights / weights.sum()
        return np.sum(weights[:, None] * curr_act_preds, axis=0)


__all__ = ["DinoSigLIPViTBackbone", "FusedMLPProjector", "LLaMa2LLMBackbone", "build_prompt", "predict_action",
           "unnormalize", "AdaptiveEnsembler"]
