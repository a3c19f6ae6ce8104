#!/usr/bin/env python3
"""Writes a TINY OpenVLA-OFT checkpoint in the exact real layout, plus reference outputs
computed by composing the original libraries' modules, for the Rust parity tests.

Rerun (from the repository root; python3 with torch, numpy, safetensors, pillow,
torchvision, timm 1.0.x, transformers 5.x, tokenizers)::

    python3 tools/make_oft_fixture.py

It rewrites ``adapters/openvla-oft/tests/fixtures/`` (except ``README.md``) completely.

What it writes (see ``adapters/openvla-oft/tests/fixtures/README.md``):

- ``tiny-oft/``: the checkpoint with f32 safetensors weights: ``config.json``
  (OpenVLAConfig layout + the ``timm_model_args`` extension), ``model-0000{1,2}-of-00002
  .safetensors`` + ``model.safetensors.index.json``, ``preprocessor_config.json``,
  ``tokenizer.json`` + ``tokenizer_config.json`` + ``special_tokens_map.json``,
  ``dataset_statistics.json``, ``action_head--150000_checkpoint.pt`` (bf16, ``module.``
  prefix) and ``proprio_projector--150000_checkpoint.pt`` (f32, ``module.`` prefix),
  both written by ``torch.save``.
- ``tiny-oft-bf16/``: the same checkpoint with the safetensors weights rounded to bf16
  and stored as bf16 (``torch_dtype`` "bfloat16"); the other files are identical copies.
- ``obs/obs{0,1,2}.json`` + PNGs: three observations (two cameras each; obs2 has 256x256
  images so the processor's bicubic resize does real work).
- ``expected/<fixture>/obs{0,1,2}.safetensors``: reference tensors (F32; I64 for ids):
  ``tokens.ids``, ``pixel_values`` (tiny-oft only: preprocessing does not depend on the
  weights), ``vision.features``, ``projector.out``, ``llm.hidden_last``, ``head.input``,
  ``actions.normalized``, ``actions``; and ``expected/<fixture>/meta.json`` with the
  prompts, token strings, normalised proprio, sequence positions, the float64 round-off
  estimate and the sensitivity table of the self-check.

How the reference is computed (everything in float32, one thread):

- images: PIL -> torchvision ``TVF.resize((224,224), BICUBIC, antialias=True)`` on the PIL
  image (= PIL ``Image.resize``), ``center_crop`` (no-op), ``to_tensor``, ``normalize``
  with the bf16-rounded ``tvf_normalize_params`` (docs/architectures.md#prismatic-vision); per image
  ``[dino3 | siglip3]``, images concatenated along channels, third_person first;
- vision: timm ``VisionTransformer``s from the two real ids with the tiny kwargs,
  ``get_intermediate_layers(n={depth-2})``, through the upstream ``PrismaticVisionBackbone``
  (vendored in ``tools/oft_reference/prismatic_modules.py``), projector, proprio projector,
  L1 head as the OFT source defines them;
- LLM: transformers ``LlamaForCausalLM`` (eager attention, all-zero 4-D additive mask =
  the bidirectional attention of the OFT transformers fork);
- the sequence construction of ``predict_action`` (vendored line by line).

A self-check runs the same pipeline with deliberate mistakes (causal mask, wrong readout
block, no shift, ...) and asserts that each moves the actions by more than 1e-3, so a
1e-4 parity test can see them; it also re-runs everything in float64 to estimate the
float32 round-off of the reference itself.

Determinism: every tensor is drawn from a generator seeded by SEED + crc32(name);
safetensors metadata is only {"format": "pt"}; JSON is written with sorted keys.
"""

import collections
import copy
import json
import math
import os
import shutil
import sys
import zlib
from functools import partial

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import timm  # noqa: E402
import torchvision.transforms.functional as TVF  # noqa: E402
import transformers  # noqa: E402
from PIL import Image  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402
from tokenizers import AddedToken, Tokenizer, decoders, models, normalizers, processors  # noqa: E402
from torchvision.transforms import InterpolationMode  # noqa: E402
from transformers import LlamaConfig, LlamaForCausalLM  # noqa: E402
from transformers.models.llama.modeling_llama import LlamaRMSNorm  # noqa: E402

from oft_reference import prismatic_modules as pm  # noqa: E402

SEED = 20261213
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "adapters", "openvla-oft", "tests", "fixtures")

# ---------------------------------------------------------------- dimensions
DINO_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
SIGLIP_ID = "vit_so400m_patch14_siglip_224"
IMG = 224
PATCH = 14
DINO = dict(embed_dim=64, depth=4, num_heads=4, mlp_ratio=4.0)  # hd 16, mlp 256, readout block 2
SIGLIP = dict(embed_dim=48, depth=3, num_heads=6, mlp_ratio=3.7362)  # hd 8, mlp int(48*3.7362)=179, readout 1
# The kwargs passed to timm.create_model(id, pretrained=False, **kwargs); stored verbatim in
# config.json "timm_model_args". num_classes / img_size / act_layer are what upstream passes;
# the others override the registry's model_args (patch 14, reg4, init_values, no_embed_class,
# class_token, global_pool restated for clarity: they equal the real ones).
TIMM_MODEL_ARGS = {
    DINO_ID: dict(
        num_classes=0, img_size=IMG, act_layer=None, patch_size=PATCH,
        embed_dim=DINO["embed_dim"], depth=DINO["depth"], num_heads=DINO["num_heads"],
        mlp_ratio=DINO["mlp_ratio"], init_values=1e-5, reg_tokens=4, no_embed_class=True,
    ),
    SIGLIP_ID: dict(
        num_classes=0, img_size=IMG, act_layer=None, patch_size=PATCH,
        embed_dim=SIGLIP["embed_dim"], depth=SIGLIP["depth"], num_heads=SIGLIP["num_heads"],
        mlp_ratio=SIGLIP["mlp_ratio"], class_token=False, global_pool="map",
    ),
}
LLM = dict(hidden_size=64, intermediate_size=172, num_hidden_layers=2, num_attention_heads=4,
           num_key_value_heads=4, rms_norm_eps=1e-6, rope_theta=10000.0, max_position_embeddings=2048)
ACTION_DIM, NUM_ACTIONS_CHUNK, PROPRIO_DIM = 7, 8, 8
PAD_TO_MULTIPLE_OF = 64
UNNORM_KEY = "libero_spatial_no_noops"
STEP = 150000

# ---------------------------------------------------------------- tokenizer
BASE_CHARS = ["▁"] + [chr(c) for c in range(ord("a"), ord("z") + 1)] + \
    [chr(c) for c in range(ord("A"), ord("Z") + 1)] + [str(d) for d in range(10)] + list(":?.,!'-")
# Whole words (with the SentencePiece word-start marker). "ramekin" is deliberately absent
# (it splits into pieces); "café" has "▁caf" and the "é" falls back to bytes <0xC3><0xA9>.
WORDS = ["▁In", "▁What", "▁action", "▁should", "▁the", "▁robot", "▁take", "▁to", "Out",
         "▁pick", "▁up", "▁black", "▁bowl", "▁between", "▁plate", "▁and", "▁place", "▁it", "▁on",
         "▁put", "▁red", "▁block", "▁in", "▁near", "▁caf", "▁sign", "▁open", "▁top", "▁drawer",
         "▁of", "▁cabinet", "▁stove", "▁turn", "▁push", "▁cream", "▁cheese", "▁box", "▁basket",
         "▁wine", "▁bottle", "▁rack", "▁mug", "▁left", "▁right", "▁next", "▁from", "▁table",
         "▁small", "▁wooden", "▁cookie", "▁middle", "▁alphabet", "▁soup", "▁sauce", "▁tomato"]
SUBWORDS = [("i", "n"), ("e", "r"), ("e", "k"), ("in", "g"), ("o", "n"), ("a", "n")]


def build_tokenizer():
    """A small Llama-2-style (SentencePiece-converted) tokenizer.json."""
    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2}
    for b in range(256):
        vocab[f"<0x{b:02X}>"] = len(vocab)  # ids 3..258 as in Llama ("\n" = <0x0A> = 13)
    merges = []

    def add(tok):
        if tok not in vocab:
            vocab[tok] = len(vocab)

    for c in BASE_CHARS:
        add(c)
    for w in WORDS:
        cur = w[0]
        for ch in w[1:]:
            new = cur + ch
            if new not in vocab:
                merges.append((cur, ch))
                add(new)
            cur = new
    for a, b in SUBWORDS:
        if a + b not in vocab:
            merges.append((a, b))
            add(a + b)
    tok = Tokenizer(models.BPE(vocab=vocab, merges=merges, unk_token="<unk>", fuse_unk=True, byte_fallback=True))
    tok.normalizer = normalizers.Sequence([normalizers.Prepend("▁"), normalizers.Replace(" ", "▁")])
    tok.pre_tokenizer = None
    tok.decoder = decoders.Sequence([decoders.Replace("▁", " "), decoders.ByteFallback(), decoders.Fuse(),
                                     decoders.Strip(" ", 1, 0)])
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in ("<unk>", "<s>", "</s>")])
    tok.post_processor = processors.TemplateProcessing(
        single="<s> $A", pair="<s> $A <s> $B", special_tokens=[("<s>", 1)])
    base = len(vocab)
    tok.add_special_tokens([AddedToken("<PAD>", special=True, normalized=False)])  # OpenVLA's pad, id = base
    assert tok.token_to_id("<PAD>") == base
    rows = int(math.ceil((base + 1) / PAD_TO_MULTIPLE_OF) * PAD_TO_MULTIPLE_OF)
    return tok, base, rows


def tokenizer_side_files(pad_id):
    def at(content, id_):
        return {"content": content, "lstrip": False, "normalized": False, "rstrip": False,
                "single_word": False, "special": True}
    cfg = {
        "add_bos_token": True, "add_eos_token": False,
        "added_tokens_decoder": {"0": at("<unk>", 0), "1": at("<s>", 1), "2": at("</s>", 2),
                                 str(pad_id): at("<PAD>", pad_id)},
        "bos_token": "<s>", "clean_up_tokenization_spaces": False, "eos_token": "</s>", "legacy": False,
        "model_max_length": 2048, "pad_token": "<PAD>", "padding_side": "right",
        "sp_model_kwargs": {}, "tokenizer_class": "LlamaTokenizer", "unk_token": "<unk>",
        "use_default_system_prompt": False,
    }
    tok_obj = lambda s: {"content": s, "lstrip": False, "normalized": False, "rstrip": False, "single_word": False}  # noqa: E731
    special = {"bos_token": tok_obj("<s>"), "eos_token": tok_obj("</s>"), "pad_token": tok_obj("<PAD>"),
               "unk_token": tok_obj("<unk>")}
    return cfg, special


# ---------------------------------------------------------------- statistics
def dataset_statistics():
    # Plausible LIBERO-spatial-like values (made up). Action: BOUNDS_Q99 with the gripper
    # (last dim) passed through (mask False). Proprio has no mask, like the real file.
    a = dict(
        mean=[0.1534, 0.1349, -0.1439, -0.0052, 0.0148, -0.0085, -0.0532],
        std=[0.4126, 0.3408, 0.5015, 0.0374, 0.0683, 0.0789, 0.9973],
        max=[0.9375, 0.9375, 0.9375, 0.1971, 0.3354, 0.3750, 1.0],
        min=[-0.9375, -0.9375, -0.9375, -0.1875, -0.3675, -0.3600, -1.0],
        # gripper q01/q99 deliberately not -1/+1 (real LIBERO: -1/+1, where the mask is
        # invisible) so that ignoring the mask changes the actions
        q01=[-0.7453, -0.6664, -0.9375, -0.1071, -0.2036, -0.1882, -0.5],
        q99=[0.9375, 0.8705, 0.9375, 0.1339, 0.2241, 0.2886, 1.0],
        mask=[True] * 6 + [False],
    )
    p = dict(
        mean=[-0.0242, 0.1063, 1.0557, 3.0659, -0.1145, 0.0081, 0.0265, -0.0275],
        std=[0.1010, 0.1513, 0.0880, 0.1306, 0.5213, 0.3110, 0.0147, 0.0142],
        max=[0.1889, 0.3973, 1.2598, 3.4372, 1.3567, 1.1001, 0.0412, 0.0013],
        min=[-0.4828, -0.3255, 0.8933, 2.4950, -1.4314, -0.8512, 0.0012, -0.0420],
        q01=[-0.3456, -0.2593, 0.9153, 2.6427, -1.1278, -0.6584, 0.0016, -0.0400],
        q99=[0.1371, 0.3372, 1.2217, 3.3064, 0.9637, 0.8002, 0.0403, -0.0017],
    )
    return {UNNORM_KEY: {"action": a, "proprio": p, "num_transitions": 52970, "num_trajectories": 432}}


def config_norm_stats():
    # What a fine-tuned OFT config.json still carries: the base model's OXE stats (docs/architectures.md, OpenVLA-OFT).
    return {"bridge_orig": {
        "action": dict(mean=[0.0002, 0.0001, -0.0001, -0.0002, -0.0003, 0.0002, 0.5764],
                       std=[0.0097, 0.0136, 0.0126, 0.0283, 0.0306, 0.0769, 0.4974],
                       max=[0.4158, 0.4023, 0.3728, 0.3738, 1.2911, 3.1435, 1.0],
                       min=[-0.4007, -0.1380, -0.2257, -1.8685, -0.5327, -3.1351, 0.0],
                       q01=[-0.0290, -0.0417, -0.0261, -0.0806, -0.0924, -0.2043, 0.0],
                       q99=[0.0283, 0.0408, 0.0405, 0.0817, 0.0784, 0.2047, 1.0],
                       mask=[True] * 6 + [False]),
        "proprio": dict(mean=[0.0] * 7, std=[0.0] * 7, max=[0.0] * 7, min=[0.0] * 7, q01=[0.0] * 7, q99=[0.0] * 7),
        "num_transitions": 2135463, "num_trajectories": 60064}}


# ---------------------------------------------------------------- observations
OBS = {
    "obs0": dict(size=224, seeds=(11, 12),
                 prompt="pick up the black bowl between the plate and the ramekin and place it on the plate",
                 # dim 2 above q99 (clipped to +1)
                 state=[-0.0513, 0.1742, 1.3012, 3.0391, -0.2417, 0.1538, 0.0281, -0.0297]),
    "obs1": dict(size=224, seeds=(21, 22),
                 # upper-case "P" (upstream lower()s the task label) and a byte-fallback "é"
                 prompt="Put the red block in the bowl near the café sign",
                 # dim 0 below q01 (clipped to -1)
                 state=[-0.4012, -0.0931, 1.0113, 2.9276, 0.3349, -0.4105, 0.0133, -0.0118]),
    "obs2": dict(size=256, seeds=(31, 32),
                 prompt="open the top drawer of the cabinet",
                 state=[0.0733, 0.2514, 1.1206, 3.1870, -0.6521, 0.3377, 0.0372, -0.0361]),
}
CAMERAS = ["third_person", "wrist"]


def make_image(size, seed):
    """A deterministic synthetic RGB image with gradients, sharp edges and stripes."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64) / size
    img = np.zeros((size, size, 3))
    for c in range(3):
        a, b, ph = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0, 6.28)
        img[..., c] = 0.5 + 0.25 * (a * xx + b * yy) + 0.15 * np.sin(ph + 9 * (a * yy - b * xx))
    for _ in range(6):  # rectangles
        x0, y0 = rng.integers(0, size - 20, 2)
        w, h = rng.integers(10, size // 3, 2)
        img[y0:y0 + h, x0:x0 + w] = rng.uniform(0, 1, 3)
    for _ in range(4):  # discs
        cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.04, 0.15)
        img[(xx - cx) ** 2 + (yy - cy) ** 2 < r * r] = rng.uniform(0, 1, 3)
    y0 = rng.integers(0, size - 40)  # a band of fine stripes (period 3-4 px)
    img[y0:y0 + 30, :, :] = (np.sin(xx[y0:y0 + 30] * size * 1.9)[..., None] > 0) * rng.uniform(0.2, 1, 3)
    return Image.fromarray(np.clip(np.round(img * 255), 0, 255).astype(np.uint8), "RGB")


# ---------------------------------------------------------------- weights
def seeded_normal(name, shape):
    g = torch.Generator().manual_seed(SEED + zlib.crc32(name.encode()))
    return torch.randn(shape, generator=g, dtype=torch.float64)


def seeded_uniform(name, shape, lo, hi):
    g = torch.Generator().manual_seed(SEED + zlib.crc32(name.encode()))
    return lo + (hi - lo) * torch.rand(shape, generator=g, dtype=torch.float64)


# Gains above 1 on the layers that feed an attention softmax or a GELU: sharper attention
# and GELU inputs of a few units make the erf/tanh GELU and similar small convention
# differences visible in the actions (docs/architectures.md#reference-fixtures).
GAINS = [("attn.qkv.weight", 1.5), ("mlp.fc1.weight", 2.0),
         ("q_proj.weight", 2.0), ("k_proj.weight", 2.0),
         ("gate_proj.weight", 1.5), ("up_proj.weight", 1.5), ("proprio_projector.fc1.weight", 2.5)]


def init_module(module, prefix, round_bf16=False):
    """Unit-gain init (docs/architectures.md#reference-fixtures) so that convention mistakes are visible."""
    norm_params = set()
    for mname, m in module.named_modules():
        if isinstance(m, (nn.LayerNorm, LlamaRMSNorm)):
            for pname, _ in m.named_parameters(recurse=False):
                norm_params.add(f"{mname}.{pname}" if mname else pname)
    with torch.no_grad():
        for pname, p in module.named_parameters():
            name = prefix + pname
            leaf = pname.rsplit(".", 1)[-1]
            if pname in norm_params and leaf == "weight":
                v = 1.0 + 0.1 * seeded_normal(name, p.shape)
            elif leaf == "bias":
                v = 0.05 * seeded_normal(name, p.shape)
            elif leaf == "scale_factor":  # LayerScale: U(0.2, 1), not 1e-5
                v = seeded_uniform(name, p.shape, 0.2, 1.0)
            elif leaf in ("cls_token", "reg_token", "pos_embed", "latent"):
                v = 0.3 * seeded_normal(name, p.shape)
            elif pname.endswith("embed_tokens.weight"):
                v = 0.5 * seeded_normal(name, p.shape)
            elif p.dim() >= 2:
                fan_in = int(np.prod(p.shape[1:]))
                gain = next((g for pat, g in GAINS if pat in name), 1.0)
                v = gain * seeded_normal(name, p.shape) / math.sqrt(fan_in)
            else:
                raise ValueError(f"no init rule for {name} {tuple(p.shape)}")
            if round_bf16:
                v = v.to(torch.bfloat16)
            p.copy_(v.to(p.dtype))


class TinyOpenVLA(nn.Module):
    """Container whose state_dict keys are the HF OpenVLA names (docs/checkpoints.md)."""

    def __init__(self, llm_config):
        super().__init__()
        self.vision_backbone = pm.PrismaticVisionBackbone(
            use_fused_vision_backbone=True, image_sizes=[IMG, IMG], timm_model_ids=[DINO_ID, SIGLIP_ID],
            timm_override_act_layers=[None, None], timm_model_args=TIMM_MODEL_ARGS)
        self.projector = pm.PrismaticProjector(True, self.vision_backbone.embed_dim, llm_config.hidden_size)
        self.language_model = LlamaForCausalLM(llm_config)


class DDPLike(nn.Module):
    """state_dict() of a DistributedDataParallel wrapper: keys and _metadata under `module.`."""

    def __init__(self, module):
        super().__init__()
        self.module = module


def llm_config(rows, pad_id):
    return LlamaConfig(vocab_size=rows, pad_token_id=pad_id, bos_token_id=1, eos_token_id=2,
                       tie_word_embeddings=False, attn_implementation="eager", **LLM)


def build_models(rows, pad_id):
    torch.manual_seed(SEED)
    vla = TinyOpenVLA(llm_config(rows, pad_id)).eval()
    init_module(vla, "")
    head = pm.L1RegressionActionHead(input_dim=LLM["hidden_size"], hidden_dim=LLM["hidden_size"],
                                     action_dim=ACTION_DIM, num_actions_chunk=NUM_ACTIONS_CHUNK).eval()
    init_module(head, "action_head.", round_bf16=True)  # the real file is bf16
    proprio = pm.ProprioProjector(llm_dim=LLM["hidden_size"], proprio_dim=PROPRIO_DIM).eval()
    init_module(proprio, "proprio_projector.")
    return vla, head, proprio


# ---------------------------------------------------------------- file writers
def write_json(path, obj):
    with open(path, "w") as f:
        f.write(json.dumps(obj, indent=2, sort_keys=True, ensure_ascii=False) + "\n")


def preprocessor_config():
    means = [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]]
    stds = [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]]
    bf = lambda v: torch.tensor(v, dtype=torch.bfloat16).float().tolist()  # noqa: E731
    tvf_norm = [{"inplace": False, "mean": bf(m), "std": bf(s)} for m, s in zip(means, stds)]
    assert tvf_norm[0]["mean"] == [0.484375, 0.455078125, 0.40625]
    assert tvf_norm[0]["std"] == [0.228515625, 0.2236328125, 0.224609375]
    return {
        "auto_map": {"AutoImageProcessor": "processing_prismatic.PrismaticImageProcessor",
                     "AutoProcessor": "processing_prismatic.PrismaticProcessor"},
        "image_processor_type": "PrismaticImageProcessor",
        "image_resize_strategy": "resize-naive",
        "input_sizes": [[3, IMG, IMG], [3, IMG, IMG]],
        "interpolations": ["bicubic", "bicubic"],
        "means": means, "stds": stds,
        "processor_class": "PrismaticProcessor",
        "tvf_crop_params": [{"output_size": [IMG, IMG]}, {"output_size": [IMG, IMG]}],
        "tvf_do_letterbox": False, "tvf_letterbox_fill": None,
        "tvf_normalize_params": tvf_norm,
        # interpolation 3 = PIL BICUBIC (TVF.pil_modes_mapping), as serialised upstream
        "tvf_resize_params": [{"antialias": True, "interpolation": 3, "max_size": None, "size": [IMG, IMG]}] * 2,
        "use_fused_vision_backbone": True,
    }


def config_json(rows, pad_id, dtype_name):
    text_config = dict(LLM)
    text_config.update(model_type="llama", vocab_size=rows, pad_token_id=pad_id, torch_dtype=dtype_name)
    return {
        "arch_specifier": "no-align+fused-gelu-mlp",
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig",
                     "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"},
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive",
        "image_sizes": [IMG, IMG],
        "llm_backbone_id": "llama2-7b-pure",
        "llm_max_length": 2048,
        "model_type": "openvla",
        "n_action_bins": 256,
        "norm_stats": config_norm_stats(),
        "output_projector_states": False,
        "pad_to_multiple_of": PAD_TO_MULTIPLE_OF,
        "pad_token_id": pad_id,
        "text_config": text_config,
        "timm_model_args": TIMM_MODEL_ARGS,  # ecovla extension: absent in real checkpoints
        "timm_model_ids": [DINO_ID, SIGLIP_ID],
        "timm_override_act_layers": [None, None],
        "torch_dtype": dtype_name,
        "transformers_version": "4.40.1",
        "use_fused_vision_backbone": True,
        "vision_backbone_id": "dinosiglip-vit-so-224px",
    }


def write_shards(dirpath, state, dtype):
    keys = list(state.keys())  # module order: vision_backbone, projector, language_model
    split = keys.index("language_model.model.layers.1.self_attn.q_proj.weight")
    shards = [keys[:split], keys[split:]]
    weight_map, total = {}, 0
    for i, ks in enumerate(shards):
        fname = f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors"
        tensors = {k: state[k].detach().to(dtype).contiguous() for k in ks}
        save_file(tensors, os.path.join(dirpath, fname), metadata={"format": "pt"})
        for k, t in tensors.items():
            weight_map[k] = fname
            total += t.numel() * t.element_size()
    write_json(os.path.join(dirpath, "model.safetensors.index.json"),
               {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))})


def save_pt(module, path):
    sd = DDPLike(module).state_dict()
    assert all(k.startswith("module.") for k in sd)
    torch.save(sd, path)


# ---------------------------------------------------------------- reference pipeline
def preprocess(img, norm_params, resize="bicubic-antialias"):
    """PrismaticImageProcessor.apply_transform with the stored tvf params (resize-naive)."""
    outs = []
    for npar in norm_params:
        if resize == "bicubic-antialias":
            r = TVF.resize(img, [IMG, IMG], interpolation=InterpolationMode.BICUBIC, antialias=True)
        elif resize == "bilinear":
            r = TVF.resize(img, [IMG, IMG], interpolation=InterpolationMode.BILINEAR, antialias=True)
        elif resize == "bicubic-tensor-noaa":  # torch-tensor bicubic without antialias
            t = TVF.to_tensor(img)
            t = TVF.resize(t, [IMG, IMG], interpolation=InterpolationMode.BICUBIC, antialias=False)
            r = TVF.to_pil_image(t.clamp(0, 1))
        r = TVF.center_crop(r, [IMG, IMG])
        t = TVF.to_tensor(r)
        t = TVF.normalize(t, mean=npar["mean"], std=npar["std"])
        outs.append(t)
    return torch.vstack(outs)


def load_obs(obs_dir, name):
    with open(os.path.join(obs_dir, f"{name}.json")) as f:
        o = json.load(f)
    imgs = [Image.open(os.path.join(obs_dir, p)).convert("RGB") for p in o["images"]]
    return o, imgs


def pixel_values_for(imgs, norm_params, resize="bicubic-antialias"):
    # get_vla_action: processor per image, then torch.cat along channels (primary first)
    return torch.cat([preprocess(im, norm_params, resize)[None] for im in imgs], dim=1)


def encode_prompt(tok, instruction, lower=True):
    task = instruction.lower() if lower else instruction
    prompt = f"In: What action should the robot take to {task}?\nOut:"
    enc = tok.encode(prompt)
    return prompt, enc


def run_reference(models, obs, imgs, tok, stats, norm_params, dtype=torch.float32, variant=None):
    """One `predict_action` call; `variant` names a deliberate mistake for the self-check."""
    variant = variant or {}
    vla, head, proprio_proj = models
    space_id = tok.token_to_id("▁")
    _, enc = encode_prompt(tok, obs["prompt"], lower=not variant.get("no_lower"))
    input_ids = torch.tensor([enc.ids], dtype=torch.long)
    if variant.get("no_bos"):
        input_ids = input_ids[:, 1:]
    attention_mask = torch.ones_like(input_ids)
    npar = norm_params
    if variant.get("full_precision_norm"):
        npar = [{"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}, {"mean": [0.5] * 3, "std": [0.5] * 3}]
    if variant.get("swap_norm"):
        npar = [norm_params[1], norm_params[0]]
    pv = pixel_values_for(imgs, npar, variant.get("resize", "bicubic-antialias"))
    if variant.get("swap_images"):
        pv = torch.cat([pv[:, 6:], pv[:, :6]], dim=1)
    pstats = stats[UNNORM_KEY]["proprio"]
    state = np.array(obs["state"], dtype=np.float64)
    if variant.get("no_proprio_clip"):
        lo, hi = np.array(pstats["q01"]), np.array(pstats["q99"])
        pnorm = 2 * (state - lo) / (hi - lo + 1e-8) - 1
    elif variant.get("proprio_raw"):
        pnorm = state
    else:
        pnorm = pm.normalize_proprio(state, pstats)
    vla.vision_backbone.set_num_images_in_input(len(imgs))
    trace = {}
    actions, nact = pm.predict_action(
        input_ids=input_ids, attention_mask=attention_mask, pixel_values=pv.to(dtype), proprio=pnorm,
        vision_backbone=vla.vision_backbone, projector=vla.projector, language_model=vla.language_model,
        proprio_projector=proprio_proj, action_head=head, action_norm_stats=stats[UNNORM_KEY]["action"],
        space_token_id=space_id, action_dim=ACTION_DIM, num_actions_chunk=NUM_ACTIONS_CHUNK,
        bidirectional=not variant.get("causal"), zero_action_embeddings=not variant.get("no_zero_actions"),
        shift=variant.get("shift", 0), with_proprio=not variant.get("no_proprio"),
        append_space=not variant.get("no_space"), trace=trace)
    astats = stats[UNNORM_KEY]["action"]
    if variant.get("unnorm_no_mask"):
        actions = pm.unnormalize_actions(nact.float().numpy(), {k: v for k, v in astats.items() if k != "mask"})
    if variant.get("unnorm_minmax"):
        actions = pm.unnormalize_actions(nact.float().numpy(), dict(astats, q01=astats["min"], q99=astats["max"]))
    if dtype == torch.float64:  # un-normalise the float64 actions in float64 too
        actions = pm.unnormalize_actions(nact.numpy(), astats)
    trace["pixel_values"] = pv[0]
    trace["actions"] = torch.from_numpy(np.asarray(actions))
    trace["proprio.normalized"] = pnorm
    trace["prompt_ids"] = enc.ids
    return trace


def repatch_featurizers(vla):
    """Re-apply the upstream forward monkey-patch after a deepcopy: the patched `forward` is a
    closure over the *original* featurizer, which deepcopy would keep."""
    for f in (vla.vision_backbone.featurizer, vla.vision_backbone.fused_featurizer):
        f.forward = pm.unpack_tuple(partial(f.get_intermediate_layers, n={len(f.blocks) - 2}))
    return vla


def clone_models(models, dtype=None):
    vla, head, proprio = (copy.deepcopy(m) for m in models)
    if dtype is not None:
        vla, head, proprio = vla.to(dtype), head.to(dtype), proprio.to(dtype)
    return repatch_featurizers(vla), head, proprio


def variant_models(models, kind):
    """Deep copies with one vision/projector convention changed."""
    vla, head, proprio = clone_models(models)
    vb = vla.vision_backbone
    if kind in ("dino_last_block", "siglip_last_block", "dino_last_norm", "both_last_norm", "dino_depth3"):
        for fname, f in (("dino", vb.featurizer), ("siglip", vb.fused_featurizer)):
            d = len(f.blocks)
            if kind == "both_last_norm":
                f.forward = pm.unpack_tuple(lambda x, f=f, d=d: f.get_intermediate_layers(x, n={d - 1}, norm=True))
            elif kind.startswith(fname):
                n = {"last_block": d - 1, "last_norm": d - 1, "depth3": d - 3}[kind.split("_", 1)[1]]
                norm = kind.endswith("norm")
                f.forward = pm.unpack_tuple(lambda x, f=f, n=n, norm=norm: f.get_intermediate_layers(x, n={n}, norm=norm))
    elif kind == "vision_gelu_tanh":
        for f in (vb.featurizer, vb.fused_featurizer):
            for blk in f.blocks:
                blk.mlp.act = nn.GELU(approximate="tanh")
    elif kind == "projector_gelu_tanh":
        vla.projector.act_fn1 = nn.GELU(approximate="tanh")
        vla.projector.act_fn2 = nn.GELU(approximate="tanh")
    elif kind == "proprio_gelu_tanh":
        proprio.act_fn1 = nn.GELU(approximate="tanh")
    elif kind == "no_layerscale":
        with torch.no_grad():
            for blk in vb.featurizer.blocks:
                blk.ls1.scale_factor.fill_(1.0)
                blk.ls2.scale_factor.fill_(1.0)
    elif kind == "siglip_first":
        orig = pm.PrismaticVisionBackbone.forward

        def fwd(pixel_values, vb=vb):
            images = torch.split(pixel_values, [6] * vb.num_images_in_input, dim=1)
            out = []
            for img in images:
                a, b = torch.split(img, [3, 3], dim=1)
                out.append(torch.cat([vb.fused_featurizer(b), vb.featurizer(a)], dim=2))
            return torch.cat(out, dim=1)
        vb.forward = fwd
        del orig
    elif kind == "rms_eps_1e-5":
        for m in vla.language_model.modules():
            if isinstance(m, LlamaRMSNorm):
                m.variance_epsilon = 1e-5
    elif kind == "head_ln_eps_1e-6":
        for m in head.modules():
            if isinstance(m, nn.LayerNorm):
                m.eps = 1e-6
    elif kind == "vit_ln_eps_1e-5":
        for f in (vb.featurizer, vb.fused_featurizer):
            for m in f.modules():
                if isinstance(m, nn.LayerNorm):
                    m.eps = 1e-5
    elif kind == "rope_theta_1e6":
        rot = vla.language_model.model.rotary_emb
        dim = LLM["hidden_size"] // LLM["num_attention_heads"]
        inv = 1.0 / (1e6 ** (torch.arange(0, dim, 2, dtype=torch.int64).float() / dim))
        rot.inv_freq.copy_(inv)
        rot.original_inv_freq = inv
    elif kind == "no_rope":
        rot = vla.language_model.model.rotary_emb
        rot.inv_freq.zero_()
        rot.original_inv_freq = rot.inv_freq.clone()
    return vla, head, proprio


# Tolerances suggested for the Rust parity tests (max abs error; see README.md). They sit
# ~5-10x above the float32-vs-float64 round-off of this reference (meta.json).
TOLERANCES_F32 = {"pixel_values": 1e-6, "vision.features": 1e-4, "projector.out": 5e-5, "llm.hidden_last": 1.5e-4,
                  "head.input": 5e-5, "actions.normalized": 5e-5, "actions": 5e-5}

# (label, model variant, pipeline variant, tensor that must show it). A check passes when
# that tensor moves by more than 1e-3 ("actions") or by more than 10x its f32 tolerance
# (an intermediate tensor: the erf/tanh GELU difference is at most ~1e-4 relative, so it
# is only guaranteed visible where it enters, as a wrong GELU variant shows: ~4e-5 on the actions, 1e-3 on
# the features).
SELF_CHECKS = [
    ("causal attention instead of bidirectional", None, {"causal": True}, "actions"),
    ("no one-position shift of the action slice", None, {"shift": 1}, "actions"),
    ("action embeddings not zeroed", None, {"no_zero_actions": True}, "actions"),
    ("no '▁' token appended", None, {"no_space": True}, "actions"),
    ("no BOS", None, {"no_bos": True}, "actions"),
    ("no proprio token", None, {"no_proprio": True}, "actions"),
    ("proprio not normalised", None, {"proprio_raw": True}, "actions"),
    ("proprio normalised without clip", None, {"no_proprio_clip": True}, "actions"),
    ("images swapped (wrist first)", None, {"swap_images": True}, "actions"),
    ("DINO/SigLIP normalisation swapped", None, {"swap_norm": True}, "actions"),
    ("full-precision means/stds instead of bf16 tvf_normalize_params", None, {"full_precision_norm": True}, "actions"),
    ("DINO last block instead of depth-2", "dino_last_block", {}, "actions"),
    ("SigLIP last block instead of depth-2", "siglip_last_block", {}, "actions"),
    ("DINO block depth-3 instead of depth-2", "dino_depth3", {}, "actions"),
    ("last block + final norm (both towers)", "both_last_norm", {}, "actions"),
    ("SigLIP features first in the concat", "siglip_first", {}, "actions"),
    ("LayerScale ignored (DINO)", "no_layerscale", {}, "actions"),
    ("tanh GELU in the ViT MLPs", "vision_gelu_tanh", {}, "vision.features"),
    ("tanh GELU in the projector", "projector_gelu_tanh", {}, "projector.out"),
    ("tanh GELU in the proprio projector", "proprio_gelu_tanh", {}, "llm.hidden_last"),
    ("no RoPE", "no_rope", {}, "actions"),
    ("RoPE theta 1e6 instead of 1e4", "rope_theta_1e6", {}, "actions"),
    ("prompt not lower-cased (obs1 only)", None, {"no_lower": True}, "actions"),
    ("bilinear instead of bicubic resize (obs2 only)", None, {"resize": "bilinear"}, "actions"),
    ("tensor bicubic without antialias (obs2 only)", None, {"resize": "bicubic-tensor-noaa"}, "actions"),
    ("actions un-normalised without the mask", None, {"unnorm_no_mask": True}, "actions"),
    ("actions un-normalised with min/max instead of q01/q99", None, {"unnorm_minmax": True}, "actions"),
    ("Llama RMSNorm eps 1e-5 instead of 1e-6 (informational)", "rms_eps_1e-5", {}, None),
    ("ViT LayerNorm eps 1e-5 instead of 1e-6 (informational)", "vit_ln_eps_1e-5", {}, None),
    ("head LayerNorm eps 1e-6 instead of 1e-5 (informational)", "head_ln_eps_1e-6", {}, None),
]
CONTRACT = ["tokens.ids", "pixel_values", "vision.features", "projector.out", "llm.hidden_last",
            "head.input", "actions.normalized", "actions"]


def maxabs(a, b):
    return float((torch.as_tensor(a, dtype=torch.float64) - torch.as_tensor(b, dtype=torch.float64)).abs().max())


def main():
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    print(f"torch {torch.__version__}, timm {timm.__version__}, transformers {transformers.__version__}")

    if os.path.isdir(OUT):
        for entry in os.listdir(OUT):
            if entry != "README.md":
                p = os.path.join(OUT, entry)
                shutil.rmtree(p) if os.path.isdir(p) else os.remove(p)
    os.makedirs(OUT, exist_ok=True)

    tok, base_vocab, rows = build_tokenizer()
    pad_id = base_vocab
    stats = dataset_statistics()
    pre = preprocessor_config()
    norm_params = pre["tvf_normalize_params"]

    vla, head, proprio = build_models(rows, pad_id)
    state = vla.state_dict()
    bf16_state = {k: v.to(torch.bfloat16) for k, v in state.items()}

    # ---- checkpoint dirs
    fixtures = {"tiny-oft": (torch.float32, "float32"), "tiny-oft-bf16": (torch.bfloat16, "bfloat16")}
    for fx, (dt, dtname) in fixtures.items():
        d = os.path.join(OUT, fx)
        os.makedirs(d)
        write_json(os.path.join(d, "config.json"), config_json(rows, pad_id, dtname))
        write_shards(d, state, dt)
        write_json(os.path.join(d, "preprocessor_config.json"), pre)
        tok.save(os.path.join(d, "tokenizer.json"))
        tcfg, special = tokenizer_side_files(pad_id)
        write_json(os.path.join(d, "tokenizer_config.json"), tcfg)
        write_json(os.path.join(d, "special_tokens_map.json"), special)
        write_json(os.path.join(d, "dataset_statistics.json"), stats)
        save_pt(head.to(torch.bfloat16), os.path.join(d, f"action_head--{STEP}_checkpoint.pt"))
        save_pt(proprio, os.path.join(d, f"proprio_projector--{STEP}_checkpoint.pt"))
    head = head.float()

    # ---- observations
    obs_dir = os.path.join(OUT, "obs")
    os.makedirs(obs_dir)
    for name, spec in OBS.items():
        files = []
        for cam, seed in zip(CAMERAS, spec["seeds"]):
            fn = f"{name}_{cam}.png"
            make_image(spec["size"], seed).save(os.path.join(obs_dir, fn))
            files.append(fn)
        write_json(os.path.join(obs_dir, f"{name}.json"),
                   {"images": files, "state": spec["state"], "prompt": spec["prompt"]})

    # ---- sanity: the files load back into the original modules, and the tokenizer
    #      agrees with transformers' AutoTokenizer on the same directory
    d32 = os.path.join(OUT, "tiny-oft")
    loaded = {}
    for fname in sorted(os.listdir(d32)):
        if fname.endswith(".safetensors"):
            loaded.update(load_file(os.path.join(d32, fname)))
    check = TinyOpenVLA(llm_config(rows, pad_id)).eval()
    check.load_state_dict(loaded, strict=True)
    hsd = torch.load(os.path.join(d32, f"action_head--{STEP}_checkpoint.pt"), weights_only=True)
    assert all(v.dtype == torch.bfloat16 for v in hsd.values())
    psd = torch.load(os.path.join(d32, f"proprio_projector--{STEP}_checkpoint.pt"), weights_only=True)
    assert all(v.dtype == torch.float32 for v in psd.values())
    from transformers import AutoTokenizer
    import tempfile
    tmp_tok = tempfile.mkdtemp()
    for fname in ("tokenizer.json", "tokenizer_config.json", "special_tokens_map.json"):
        shutil.copy(os.path.join(d32, fname), tmp_tok)
    hf_tok = AutoTokenizer.from_pretrained(tmp_tok)
    print(f"transformers AutoTokenizer class: {type(hf_tok).__name__}")
    tok_file = Tokenizer.from_file(os.path.join(d32, "tokenizer.json"))
    for spec in OBS.values():
        prompt, enc = encode_prompt(tok_file, spec["prompt"])
        hf_ids = hf_tok(prompt)["input_ids"]
        if hf_ids != enc.ids:
            print(f"NOTE: transformers AutoTokenizer ({type(hf_tok).__name__}) differs from tokenizer.json:\n"
                  f"  {hf_ids}\n  {enc.ids}")
        else:
            print(f"AutoTokenizer agrees with tokenizer.json on {spec['prompt']!r}")
    shutil.rmtree(tmp_tok)

    # ---- the processor's resize on a PIL image is PIL's own bicubic resize
    for name, spec in OBS.items():
        _, imgs = load_obs(obs_dir, name)
        for im in imgs:
            a = TVF.resize(im, [IMG, IMG], interpolation=InterpolationMode.BICUBIC, antialias=True)
            b = im.resize((IMG, IMG), Image.Resampling.BICUBIC)
            assert np.array_equal(np.asarray(a), np.asarray(b)), name

    # ---- reference outputs
    models32 = (vla, head, proprio)
    bf16_vla = repatch_featurizers(copy.deepcopy(vla))
    bf16_vla.load_state_dict({k: v.float() for k, v in bf16_state.items()})
    models_bf16w = (bf16_vla, head, proprio)  # bf16-rounded weights, f32 compute
    meta = {fx: {"obs": {}} for fx in fixtures}
    results = {}
    for fx, models in (("tiny-oft", models32), ("tiny-oft-bf16", models_bf16w)):
        edir = os.path.join(OUT, "expected", fx)
        os.makedirs(edir)
        results[fx] = {}
        for name in OBS:
            obs, imgs = load_obs(obs_dir, name)
            with torch.no_grad():
                tr = run_reference(models, obs, imgs, tok_file, stats, norm_params)
                tr64 = run_reference(clone_models(models, torch.float64), obs, imgs, tok_file,
                                     stats, norm_params, dtype=torch.float64)
            results[fx][name] = tr
            out = {"tokens.ids": tr["tokens.ids"].to(torch.int64)}
            for k in CONTRACT[1:]:
                if k == "pixel_values" and fx != "tiny-oft":
                    continue
                out[k] = torch.as_tensor(tr[k]).to(torch.float32).contiguous()
            save_file(out, os.path.join(edir, f"{name}.safetensors"), metadata={"format": "pt"})
            roundoff = {k: maxabs(tr[k], tr64[k]) for k in CONTRACT[2:]}
            pos = {"num_patches_incl_proprio": tr["num_patches"], "num_prompt_tokens": tr["num_prompt_tokens"],
                   "seq_len": tr["seq_len"],
                   "action_slice": [tr["num_patches"] + tr["num_prompt_tokens"],
                                    tr["num_patches"] + tr["num_prompt_tokens"] + ACTION_DIM * NUM_ACTIONS_CHUNK],
                   "first_action_placeholder": 1 + tr["num_patches"] + tr["num_prompt_tokens"]}
            prompt, enc = encode_prompt(tok_file, obs["prompt"])
            meta[fx]["obs"][name] = {
                "instruction": obs["prompt"], "prompt": prompt, "token_ids": tr["tokens.ids"].tolist(),
                "tokens": [tok_file.id_to_token(i) for i in tr["tokens.ids"].tolist()],
                "proprio_normalized": [float(x) for x in tr["proprio.normalized"]],
                "positions": pos, "f32_vs_f64_max_abs": roundoff,
                "max_abs": {k: float(torch.as_tensor(tr[k]).abs().max()) for k in CONTRACT[1:]},
            }
            print(f"{fx}/{name}: S={tr['seq_len']} ids={tr['tokens.ids'].tolist()}")
            print(f"   f32-vs-f64 round-off: " + ", ".join(f"{k} {v:.1e}" for k, v in roundoff.items()))

    # ---- pure-bf16 compute (what upstream OFT inference does; informational only)
    bf_models = clone_models(models_bf16w, torch.bfloat16)
    pure_bf16 = {}
    for name in OBS:
        obs, imgs = load_obs(obs_dir, name)
        with torch.no_grad():
            tr = run_reference(bf_models, obs, imgs, tok_file, stats, norm_params, dtype=torch.bfloat16)
        ref = results["tiny-oft-bf16"][name]
        pure_bf16[name] = {k: maxabs(tr[k].float(), ref[k]) for k in CONTRACT[2:]}
    meta["tiny-oft-bf16"]["pure_bf16_compute_vs_expected_max_abs"] = pure_bf16
    meta["tiny-oft-bf16"]["bf16_weights_vs_f32_weights_actions_max_abs"] = {
        n: maxabs(results["tiny-oft-bf16"][n]["actions"], results["tiny-oft"][n]["actions"]) for n in OBS}

    # ---- self-check: deliberate mistakes must move the actions far beyond 1e-4
    cols = ["vision.features", "projector.out", "llm.hidden_last", "actions.normalized", "actions"]
    print("\nself-check: max |delta| over the 3 observations")
    print(f"  {'mistake':<62} " + " ".join(f"{c[:12]:>12}" for c in cols))
    table = []
    failures = []
    for label, mkind, var, must in SELF_CHECKS:
        mods = variant_models(models32, mkind) if mkind else models32
        delta = {c: 0.0 for c in cols}
        for name in OBS:
            obs, imgs = load_obs(obs_dir, name)
            with torch.no_grad():
                tr = run_reference(mods, obs, imgs, tok_file, stats, norm_params, variant=var)
            ref = results["tiny-oft"][name]
            for c in cols:
                if tuple(torch.as_tensor(tr[c]).shape) == tuple(torch.as_tensor(ref[c]).shape):
                    delta[c] = max(delta[c], maxabs(tr[c], ref[c]))
                else:
                    delta[c] = float("nan")  # sequence length changed
        ok = True
        if must == "actions":
            ok = delta["actions"] > 1e-3
        elif must is not None:
            ok = delta[must] > 10 * TOLERANCES_F32[must]
        table.append({"mistake": label, "max_abs_delta": delta, "asserted_on": must})
        print(f"  {label:<62} " + " ".join(f"{delta[c]:12.2e}" for c in cols) + ("" if ok else "   <-- FAIL"))
        if not ok:
            failures.append(label)
    for fx in fixtures:
        meta[fx]["self_check"] = table
        meta[fx]["suggested_tolerances_max_abs"] = TOLERANCES_F32
    write_json(os.path.join(OUT, "expected", "tiny-oft", "meta.json"), meta["tiny-oft"])
    write_json(os.path.join(OUT, "expected", "tiny-oft-bf16", "meta.json"), meta["tiny-oft-bf16"])
    print("\npure-bf16 compute vs tiny-oft-bf16 expected:", json.dumps(pure_bf16, indent=1))
    print("bf16 weights vs f32 weights (actions):",
          meta["tiny-oft-bf16"]["bf16_weights_vs_f32_weights_actions_max_abs"])
    assert not failures, f"self-check: these mistakes are not visible: {failures}"
    print(f"\nbase vocab {base_vocab}, embedding rows {rows}, '▁' id {tok_file.token_to_id('▁')}")
    print("done:", OUT)


if __name__ == "__main__":
    main()
