#!/usr/bin/env python3
"""Writes a TINY CogACT checkpoint in the exact release layout (``CogACT/CogACT-Base``), plus
float32 reference outputs, for the Rust parity tests of ``adapters/cogact``.

Rerun (from the repository root; python3 with torch, numpy, safetensors, pillow,
torchvision, timm 1.0.x, transformers 5.x, tokenizers)::

    python3 tools/make_cogact_fixture.py [--upstream /path/to/CogACT]

It rewrites ``tiny-cogact/``, ``tokenizer/``, ``obs/`` and ``expected/tiny-cogact/`` under
``adapters/cogact/tests/fixtures/`` completely (``README.md`` and ``bad/``, which
``tools/make_cogact_bad_checkpoints.py`` writes, are left alone). With
``--upstream`` (the root of a microsoft/CogACT checkout, the directory holding
``action_model/`` and ``sim_cogact/``) it also checks the reference against upstream's own
``ActionModel``/``DiT`` (state_dict keys, shapes, order; forward), DDIM sampler and
``AdaptiveEnsembler``, bit for bit; the files written do not depend on it.

Made with: Python 3.11.7, torch 2.15.0 (CPU), torchvision 0.29.2, timm 1.0.31,
transformers 5.27.1, tokenizers 0.23.3, safetensors 0.8.0, pillow 13.0.0, numpy 2.4.6;
upstream microsoft/CogACT b174a1b86deedfab4d198d935207e7bb0527994e and arnoldland/openvla
5603207 (the prismatic fork CogACT installs).

What it writes (see ``adapters/cogact/tests/fixtures/README.md``):

- ``tiny-cogact/``: a release directory: ``config.json`` (the ``TrainConfig`` dump of
  ``scripts/train.py`` plus the ``timm_model_args`` / ``text_config`` /
  ``action_model_args`` extension keys), ``dataset_statistics.json`` (``bridge_orig`` and
  ``fractal20220817_data``) and ``checkpoints/CogACT-Tiny.pt``: one ``torch.save({"model":
  {"action_model", "vision_backbone", "projector", "llm_backbone"}})`` of plain
  ``OrderedDict``s without ``_metadata`` (as ``training/strategies/fsdp.py`` saves), f32.
  No tokenizer, as in the real release.
- ``tokenizer/``: a small Llama-2-style ``tokenizer.json`` (+ ``tokenizer_config.json``,
  ``special_tokens_map.json``) WITHOUT ``<PAD>``: CogACT's loader adds it (id = base vocab).
- ``obs/obs{0,1,2}.json`` + PNGs: one third-person image each (224x224, 320x256, 256x256).
- ``expected/tiny-cogact/obs{0,1,2}.safetensors``: ``tokens.ids`` (I64), ``pixel_values``,
  ``vision.features``, ``projector.out``, ``llm.hidden_last``, ``cognition``, ``noise``,
  ``dit.eps_cond.first``, ``dit.eps_uncond.first``, ``dit.eps.first``, ``ddim.x``,
  ``actions.raw``, ``actions.normalized``, ``actions``; ``ensemble.safetensors`` (the
  adaptive ensemble over the three chunks, K = 2 and 7); ``meta.json``.

How the reference is computed (float32, one thread, CPU): the image transform that
``DinoSigLIPViTBackbone`` builds (timm's data config, ``Resize((224,224), bicubic)`` on the
PIL image, ``ToTensor``, ``Normalize`` with the full-precision constants); timm
``VisionTransformer``s read out with ``get_intermediate_layers(n={depth-2})`` (no final
norm); ``FusedMLPProjector``; transformers ``LlamaForCausalLM`` (eager attention, all-ones
attention mask = the default causal mask) over ``[BOS, 256 patches, prompt, ▁, </s>]``;
the cognition feature = last position of the last hidden state (after the final RMSNorm);
CogACT's DiT (``tools/cogact_reference/models.py``, timm ``Attention``/``Mlp``) with CFG 1.5
and DDIM-10 (η = 0, ``tools/cogact_reference/diffusion.py``: ε re-derived from x0, f32
coefficients per step, correctly rounded square roots); clip, gripper binarisation and the
q01/q99 un-normalisation of ``predict_action`` (numpy). The initial noise of each
observation comes from ``torch.Generator().manual_seed(NOISE_SEED + index)``.

A self-check runs the pipeline with deliberate mistakes and asserts that each moves
``actions.raw`` (or the tensor where the mistake enters) by more than 1e-3; some rows are
informational. A float64 re-run estimates the float32 round-off of the reference.

Determinism: every weight is drawn from a generator seeded by SEED + crc32(name);
safetensors metadata is only {"format": "pt"}; JSON is written with sorted keys; the
``torch.save`` zip has fixed timestamps and a content-derived serialization id.
"""

import argparse
import collections
import copy
import importlib
import importlib.util
import json
import math
import os
import shutil
import sys
import tempfile
import zlib

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import timm  # noqa: E402
import torchvision  # noqa: E402
import torchvision.transforms.functional as TVF  # noqa: E402
import transformers  # noqa: E402
import tokenizers as tokenizers_pkg  # noqa: E402
import safetensors as safetensors_pkg  # noqa: E402
import PIL  # noqa: E402
from PIL import Image  # noqa: E402
from safetensors.torch import save_file  # noqa: E402
from tokenizers import AddedToken, Tokenizer, decoders, models, normalizers, processors  # noqa: E402
from torchvision.transforms import InterpolationMode  # noqa: E402
from transformers import LlamaConfig, LlamaForCausalLM  # noqa: E402
from transformers.models.llama.modeling_llama import LlamaRMSNorm  # noqa: E402

from cogact_reference import diffusion as dfn  # noqa: E402
from cogact_reference import models as cm  # noqa: E402
from cogact_reference import prismatic as pm  # noqa: E402

SEED = 20261217
NOISE_SEED = 7000
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "adapters", "cogact", "tests", "fixtures")
FIXTURE = "tiny-cogact"
CKPT_NAME = "CogACT-Tiny.pt"
OWN_OUTPUTS = [FIXTURE, "tokenizer", "obs", os.path.join("expected", FIXTURE)]

# ---------------------------------------------------------------- dimensions
DINO_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
SIGLIP_ID = "vit_so400m_patch14_siglip_224"
IMG = 224
PATCH = 14
# Deliberately different from the OFT fixture (DINO 64, SigLIP 48, LLM 64), so that a size
# hard-coded in shared code fails on one of them.
DINO = dict(embed_dim=48, depth=4, num_heads=4, mlp_ratio=4.0)  # hd 12, mlp 192, readout block 2
SIGLIP = dict(embed_dim=40, depth=3, num_heads=4, mlp_ratio=3.7362)  # hd 10, mlp int(40*3.7362)=149, readout 1
# Exactly the kwargs passed to timm.create_model(id, pretrained=False, **kwargs); stored verbatim
# in config.json "timm_model_args". num_classes / img_size are what upstream's
# DinoSigLIPViTBackbone passes (it passes no act_layer); the others override the registry's
# model_args (patch 14, reg4, init_values, no_embed_class, class_token, global_pool are
# restated for clarity: they equal the real ones).
TIMM_MODEL_ARGS = {
    DINO_ID: dict(
        num_classes=0, img_size=IMG, patch_size=PATCH,
        embed_dim=DINO["embed_dim"], depth=DINO["depth"], num_heads=DINO["num_heads"],
        mlp_ratio=DINO["mlp_ratio"], init_values=1e-5, reg_tokens=4, no_embed_class=True,
    ),
    SIGLIP_ID: dict(
        num_classes=0, img_size=IMG, patch_size=PATCH,
        embed_dim=SIGLIP["embed_dim"], depth=SIGLIP["depth"], num_heads=SIGLIP["num_heads"],
        mlp_ratio=SIGLIP["mlp_ratio"], class_token=False, global_pool="map",
    ),
}
LLM = dict(hidden_size=48, intermediate_size=132, num_hidden_layers=2, num_attention_heads=4,
           num_key_value_heads=4, rms_norm_eps=1e-5, rope_theta=10000.0, max_position_embeddings=4096)
DIT = dict(depth=2, hidden_size=32, num_heads=4, mlp_ratio=4.0)  # "DiT-Tiny": hd 8, MLP 128
ACTION_DIM = 7
FUTURE_WINDOW, PAST_WINDOW = 15, 0  # T = 16 actions, positional_embedding (17, 32)
PAD_TO_MULTIPLE_OF = 64
UNNORM_KEY = "fractal20220817_data"
CFG_SCALE = 1.5
DDIM_STEPS = 10
ENSEMBLE_ALPHA = 0.1
ENSEMBLE_HORIZONS = (2, 7)  # google_robot, widowx_bridge (sim_cogact/cogact_policy.py)

# ---------------------------------------------------------------- tokenizer
BASE_CHARS = ["▁"] + [chr(c) for c in range(ord("a"), ord("z") + 1)] + \
    [chr(c) for c in range(ord("A"), ord("Z") + 1)] + [str(d) for d in range(10)] + list(":?.,!'-")
# Whole words with the SentencePiece word-start marker. "towel" is deliberately absent (it
# splits into pieces); capitalised words are absent too, so "Put"/"Spoon"/"Open" (what a
# port that forgets the lower-casing sees) split into other tokens.
WORDS = ["▁In", "▁What", "▁action", "▁should", "▁the", "▁robot", "▁take", "▁to", "Out",
         "▁put", "▁spoon", "▁on", "▁pick", "▁coke", "▁can", "▁open", "▁top", "▁drawer", "▁close",
         "▁middle", "▁bottom", "▁move", "▁near", "▁apple", "▁sponge", "▁orange", "▁place", "▁into",
         "▁upright", "▁bottle", "▁eggplant", "▁basket", "▁carrot", "▁plate", "▁block", "▁green",
         "▁yellow", "▁cube", "▁stack", "▁cloth", "▁left", "▁right", "▁of", "▁and", "▁in"]
SUBWORDS = [("o", "w"), ("e", "l"), ("i", "n"), ("e", "r"), ("o", "n"), ("a", "n")]


def build_tokenizer():
    """A small Llama-2-style (SentencePiece-converted) tokenizer.json, without <PAD>."""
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
    base = tok.get_vocab_size(with_added_tokens=True)
    assert base == len(vocab)
    pad_id = base  # LLaMa2LLMBackbone: tokenizer.add_special_tokens({"pad_token": "<PAD>"})
    rows = int(math.ceil((base + 1) / PAD_TO_MULTIPLE_OF) * PAD_TO_MULTIPLE_OF)
    return tok, base, pad_id, rows


def tokenizer_side_files():
    """As meta-llama/Llama-2-7b-hf ships them: no pad token."""
    def at(content):
        return {"content": content, "lstrip": False, "normalized": False, "rstrip": False,
                "single_word": False, "special": True}
    cfg = {
        "add_bos_token": True, "add_eos_token": False,
        "added_tokens_decoder": {"0": at("<unk>"), "1": at("<s>"), "2": at("</s>")},
        "bos_token": "<s>", "clean_up_tokenization_spaces": False, "eos_token": "</s>", "legacy": False,
        "model_max_length": 1000000000000000019884624838656, "pad_token": None, "padding_side": "right",
        "sp_model_kwargs": {}, "tokenizer_class": "LlamaTokenizer", "unk_token": "<unk>",
        "use_default_system_prompt": False,
    }
    tok_obj = lambda s: {"content": s, "lstrip": False, "normalized": False, "rstrip": False, "single_word": False}  # noqa: E731
    special = {"bos_token": tok_obj("<s>"), "eos_token": tok_obj("</s>"), "unk_token": tok_obj("<unk>")}
    return cfg, special


# ---------------------------------------------------------------- statistics
def dataset_statistics():
    """OpenVLA format, two datasets, invented values. The gripper (dim 6) is unmasked and its
    q01/q99 are not 0/1, so that un-normalising it by mistake is visible."""
    fractal = {
        "action": dict(
            mean=[0.0069, 0.0061, -0.0127, 0.0433, -0.0054, 0.0009, 0.5355],
            std=[0.0692, 0.0597, 0.0737, 0.1562, 0.1317, 0.1460, 0.4971],
            max=[2.9984, 22.0903, 2.7500, 1.5707, 1.5419, 1.5708, 1.0],
            min=[-2.0204, -5.4979, -2.0316, -1.5707, -1.5696, -1.5708, 0.0],
            q01=[-0.2245, -0.1481, -0.2314, -0.3518, -0.4194, -0.4336, -0.35],
            q99=[0.1792, 0.1453, 0.2178, 0.5891, 0.3531, 0.4470, 0.85],
            mask=[True] * 6 + [False],
        ),
        "proprio": dict(mean=[0.0] * 7, std=[0.0] * 7, max=[0.0] * 7, min=[0.0] * 7, q01=[0.0] * 7, q99=[0.0] * 7),
        "num_transitions": 3786400, "num_trajectories": 87212,
    }
    bridge = {
        "action": dict(
            mean=[0.0002, 0.0001, -0.0001, -0.0002, -0.0003, 0.0002, 0.5764],
            std=[0.0097, 0.0136, 0.0126, 0.0283, 0.0306, 0.0769, 0.4974],
            max=[0.4158, 0.4023, 0.3728, 0.3738, 1.2911, 3.1435, 1.0],
            min=[-0.4007, -0.1380, -0.2257, -1.8685, -0.5327, -3.1351, 0.0],
            q01=[-0.0290, -0.0417, -0.0261, -0.0806, -0.0924, -0.2043, 0.0],
            q99=[0.0283, 0.0408, 0.0405, 0.0817, 0.0784, 0.2047, 1.0],
            mask=[True] * 6 + [False],
        ),
        "proprio": dict(mean=[0.0] * 7, std=[0.0] * 7, max=[0.0] * 7, min=[0.0] * 7, q01=[0.0] * 7, q99=[0.0] * 7),
        "num_transitions": 2135463, "num_trajectories": 60064,
    }
    return {"bridge_orig": bridge, "fractal20220817_data": fractal}


# ---------------------------------------------------------------- observations
OBS = {
    # 224x224: the resize is the identity; capitals: the lower-casing matters
    "obs0": dict(size=(224, 224), seed=111, prompt="Put the Spoon on the towel"),
    # 320x256 (w x h): the naive resize SQUASHES it (no aspect-preserving crop)
    "obs1": dict(size=(320, 256), seed=121, prompt="pick coke can"),
    # 256x256: the bicubic resize does real work; capital "O"
    "obs2": dict(size=(256, 256), seed=131, prompt="Open the top drawer"),
}
CAMERA = "third_person"


def make_image(w, h, seed):
    """A deterministic synthetic RGB image with gradients, sharp edges and stripes."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    yy, xx = yy / h, xx / w
    img = np.zeros((h, w, 3))
    for c in range(3):
        a, b, ph = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0, 6.28)
        img[..., c] = 0.5 + 0.25 * (a * xx + b * yy) + 0.15 * np.sin(ph + 9 * (a * yy - b * xx))
    for _ in range(6):  # rectangles
        x0, y0 = rng.integers(0, w - 20), rng.integers(0, h - 20)
        rw, rh = rng.integers(10, w // 3), rng.integers(10, h // 3)
        img[y0:y0 + rh, x0:x0 + rw] = rng.uniform(0, 1, 3)
    for _ in range(4):  # discs
        cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.04, 0.15)
        img[(xx - cx) ** 2 + (yy - cy) ** 2 < r * r] = rng.uniform(0, 1, 3)
    y0 = rng.integers(0, h - 40)  # a band of fine stripes (period 3-4 px)
    img[y0:y0 + 30, :, :] = (np.sin(xx[y0:y0 + 30] * w * 1.9)[..., None] > 0) * rng.uniform(0.2, 1, 3)
    return Image.fromarray(np.clip(np.round(img * 255), 0, 255).astype(np.uint8), "RGB")


# ---------------------------------------------------------------- weights
def seeded_normal(name, shape):
    g = torch.Generator().manual_seed(SEED + zlib.crc32(name.encode()))
    return torch.randn(shape, generator=g, dtype=torch.float64)


def seeded_uniform(name, shape, lo, hi):
    g = torch.Generator().manual_seed(SEED + zlib.crc32(name.encode()))
    return lo + (hi - lo) * torch.rand(shape, generator=g, dtype=torch.float64)


# Gains above 1 on the layers that feed an attention softmax or a GELU: sharper attention and
# GELU inputs of a few units make small convention differences (erf vs tanh GELU, sin/cos
# order, ...) visible in the actions (architecture reference §7.34).
GAINS = [("attn.qkv.weight", 1.5), ("mlp.fc1.weight", 2.0), ("q_proj.weight", 2.0), ("k_proj.weight", 2.0),
         ("gate_proj.weight", 1.5), ("up_proj.weight", 1.5)]
# The DiT has its own gains: small ones on the x embedding and on the outputs of the two
# residual branches of each block, so that (with the final-layer fix below) the residual
# stream keeps enough of x_t for the sampler to stay O(1); a large one on qkv (sharp
# attention), which makes the blocks, and so the tanh GELU in them, matter for the actions.
# Chosen by a small search (README.md, "DiT statistics").
DIT_GAINS = [("net.x_embedder.linear.weight", 0.75), ("attn.qkv.weight", 2.1), ("attn.proj.weight", 0.3),
             ("mlp.fc1.weight", 1.5), ("mlp.fc2.weight", 0.8), ("t_embedder.mlp.0.weight", 2.0)]


def gain_for(name):
    if name.startswith("action_model.net."):
        g = next((g for pat, g in DIT_GAINS if pat in name), None)
        if g is not None:
            return g
    return next((g for pat, g in GAINS if pat in name), 1.0)


def init_module(module, prefix):
    """Unit-gain init, every tensor seeded by its checkpoint name (`<module key>.<param>`)."""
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
            elif leaf == "gamma":  # LayerScale: U(0.2, 1), not 1e-5, so that it matters
                v = seeded_uniform(name, p.shape, 0.2, 1.0)
            elif leaf in ("cls_token", "reg_token", "pos_embed", "latent", "positional_embedding"):
                v = 0.3 * seeded_normal(name, p.shape)
            elif leaf == "uncondition":  # lives in cognition space (post-RMSNorm, RMS ~ 1)
                v = seeded_normal(name, p.shape)
            elif pname.endswith("embed_tokens.weight"):
                v = 0.5 * seeded_normal(name, p.shape)
            elif p.dim() >= 2:
                fan_in = int(np.prod(p.shape[1:]))
                v = gain_for(name) * seeded_normal(name, p.shape) / math.sqrt(fan_in)
            else:
                raise ValueError(f"no init rule for {name} {tuple(p.shape)}")
            p.copy_(v.to(p.dtype))


def fix_dit_final_layer(net):
    """§7.34: a purely random DiT predicts an ε uncorrelated with x_t and DDIM diverges; make
    ε ≈ 2·pinv(W_x)·LN(h) + 0.3·random so the sample stays O(1)."""
    with torch.no_grad():
        wx = net.x_embedder.linear.weight.detach().double()  # (H, 7)
        rand = seeded_normal("action_model.net.final_layer.linear.weight", tuple(net.final_layer.linear.weight.shape))
        rand = rand / math.sqrt(wx.shape[0])
        net.final_layer.linear.weight.copy_((0.3 * rand + 2.0 * torch.linalg.pinv(wx)).float())


def llm_config(base_vocab):
    # meta-llama/Llama-2-7b-hf's config has the base vocabulary and no pad token; the
    # prismatic loader then adds <PAD> and resizes (LLaMa2LLMBackbone.__init__).
    return LlamaConfig(vocab_size=base_vocab, pad_token_id=None, bos_token_id=1, eos_token_id=2,
                       tie_word_embeddings=False, hidden_act="silu", attn_implementation="eager", **LLM)


def build_llm(base_vocab, pad_id):
    llm = LlamaForCausalLM(llm_config(base_vocab)).eval()
    llm.resize_token_embeddings(pad_id + 1, pad_to_multiple_of=PAD_TO_MULTIPLE_OF, mean_resizing=False)
    llm.config.pad_token_id = pad_id
    return llm


def build_models(base_vocab, pad_id, rows, init=True):
    torch.manual_seed(SEED)
    vision = pm.DinoSigLIPViTBackbone(DINO_ID, SIGLIP_ID, TIMM_MODEL_ARGS, default_image_size=IMG).eval()
    projector = pm.FusedMLPProjector(vision.embed_dim, LLM["hidden_size"]).eval()
    llm_backbone = pm.LLaMa2LLMBackbone(build_llm(base_vocab, pad_id)).eval()
    assert llm_backbone.llm.model.embed_tokens.weight.shape[0] == rows
    action_model = cm.ActionModel(token_size=LLM["hidden_size"], in_channels=ACTION_DIM,
                                  future_action_window_size=FUTURE_WINDOW, past_action_window_size=PAST_WINDOW,
                                  **DIT).eval()
    if init:
        init_module(vision, "vision_backbone.")
        init_module(projector, "projector.")
        init_module(llm_backbone, "llm_backbone.")
        init_module(action_model, "action_model.")
        fix_dit_final_layer(action_model.net)
    return dict(vision=vision, projector=projector, llm=llm_backbone, action=action_model)


MODULE_KEYS = [("action_model", "action"), ("vision_backbone", "vision"), ("projector", "projector"),
               ("llm_backbone", "llm")]


# ---------------------------------------------------------------- file writers
def write_json(path, obj):
    with open(path, "w") as f:
        f.write(json.dumps(obj, indent=2, sort_keys=True, ensure_ascii=False) + "\n")


def config_json(rows, pad_id):
    """scripts/train.py: draccus.dump(TrainConfig) -> yaml -> json. `vla` is the registered
    Exp_CogACT_OXE_Magic_Soup_Plus_Minus (draccus writes the choice name as `type`)."""
    vla = {
        "type": "prism-dinosiglip-224px+oxe+diffusion",
        "vla_id": "prism-dinosiglip-224px+oxe+diffusion",
        "base_vlm": "prism-dinosiglip-224px+7b",
        "freeze_vision_backbone": False, "freeze_llm_backbone": False, "unfreeze_last_llm_layer": False,
        "data_mix": "oxe_magic_soup_plus_minus", "shuffle_buffer_size": 250000,
        "epochs": 100, "max_steps": None,
        "expected_world_size": 16, "global_batch_size": 256, "per_device_batch_size": 16,
        "learning_rate": 2e-05, "weight_decay": 0.0, "max_grad_norm": 1.0,
        "lr_scheduler_type": "constant", "warmup_ratio": 0.0,
        "train_strategy": "fsdp-full-shard",
        "enable_gradient_checkpointing": True, "enable_mixed_precision_training": True,
        "reduce_in_full_precision": True,
    }
    text_config = dict(LLM)
    text_config.update(model_type="llama", hidden_act="silu", vocab_size=rows, pad_token_id=pad_id,
                       bos_token_id=1, eos_token_id=2, tie_word_embeddings=False)
    return {
        "vla": vla,
        "data_root_dir": "datasets/open-x-embodiment",
        "run_root_dir": "runs",
        "pretrained_checkpoint": None,
        "is_resume": True, "resume_step": None, "resume_epoch": None,
        "run_id": "prism-dinosiglip-224px+oxe+diffusion+n2+b16+x42--tiny-fixture",
        "run_id_note": "tiny-fixture",
        "save_interval": 2500, "image_aug": False, "seed": 42,
        "hf_token": ".hf_token",
        "trackers": ["jsonl", "wandb"], "wandb_project": "", "wandb_entity": "",
        "repeated_diffusion_steps": 8, "load_all_data_for_training": True,
        "future_action_window_size": FUTURE_WINDOW, "past_action_window_size": PAST_WINDOW,
        "action_model_type": "DiT-Tiny", "use_ema": False, "action_dim": ACTION_DIM,
        # ecovla extension (absent in real checkpoints; see README.md)
        "timm_model_args": TIMM_MODEL_ARGS,
        "text_config": text_config,
        "action_model_args": dict(DIT),
    }


def plain_state_dict(module):
    """What fsdp.py saves: a plain OrderedDict (no `_metadata`) of contiguous, unshared f32 tensors."""
    sd = module.state_dict()
    out = collections.OrderedDict()
    for k, v in sd.items():
        out[k] = v.detach().to(torch.float32).clone().contiguous()
    assert not hasattr(out, "_metadata")
    return out


def save_checkpoint(path, mods):
    model = {}
    for key, m in MODULE_KEYS:
        model[key] = plain_state_dict(mods[m])
    ptrs = [t.untyped_storage().data_ptr() for sd in model.values() for t in sd.values()]
    assert len(set(ptrs)) == len(ptrs), "tensors share storage"
    torch.save({"model": model}, path)
    return model


# ---------------------------------------------------------------- reference pipeline
FULL_NORM = [((0.485, 0.456, 0.406), (0.229, 0.224, 0.225)), ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))]
BF16_DINO_NORM = ((0.484375, 0.455078125, 0.40625), (0.228515625, 0.2236328125, 0.224609375))  # OFT's


def manual_preprocess(img, norms, resize="pil"):
    """The same transform spelled out: PIL bicubic (antialiased) to 224x224, to_tensor, normalize."""
    out = []
    for mean, std in norms:
        if resize == "pil":
            t = TVF.to_tensor(img.resize((IMG, IMG), Image.Resampling.BICUBIC))
        elif resize == "torch_bicubic_noaa":  # torch's a = -0.75 bicubic, no antialias, no uint8 rounding
            t = TVF.resize(TVF.to_tensor(img), [IMG, IMG], interpolation=InterpolationMode.BICUBIC,
                           antialias=False).clamp(0, 1)
        else:
            raise ValueError(resize)
        out.append(TVF.normalize(t, mean=list(mean), std=list(std)))
    return {"dino": out[0], "siglip": out[1]}


def pixel_values_for(img, vision, variant):
    if variant.get("resize_crop"):
        dino_t, siglip_t = vision.resize_crop_transform
        return {"dino": dino_t(img), "siglip": siglip_t(img)}
    if variant.get("dino_bf16_norm"):
        return manual_preprocess(img, [BF16_DINO_NORM, FULL_NORM[1]])
    if variant.get("resize_torch_bicubic"):
        return manual_preprocess(img, FULL_NORM, resize="torch_bicubic_noaa")
    return vision.image_transform(img)


def load_obs(obs_dir, name):
    with open(os.path.join(obs_dir, f"{name}.json")) as f:
        o = json.load(f)
    assert len(o["images"]) == 1
    return o, Image.open(os.path.join(obs_dir, o["images"][0])).convert("RGB")


def encode_prompt(tok, instruction, lower=True):
    prompt = pm.build_prompt(instruction, lower=lower)
    return prompt, tok.encode(prompt)


def noise_for(index):
    g = torch.Generator().manual_seed(NOISE_SEED + index)
    return torch.randn(1, FUTURE_WINDOW + PAST_WINDOW + 1, ACTION_DIM, generator=g, dtype=torch.float32)


def run_reference(mods, obs, img, index, tok, stats, schedule, dtype=torch.float32, variant=None):
    variant = variant or {}
    _, enc = encode_prompt(tok, obs["prompt"], lower=not variant.get("no_lower"))
    input_ids = torch.tensor([enc.ids], dtype=torch.long)
    pv = pixel_values_for(img, mods["vision"], variant)
    pv_b = {k: v[None].to(dtype) for k, v in pv.items()}
    trace = {}
    pm.predict_action(input_ids=input_ids, pixel_values=pv_b, vision_backbone=mods["vision"],
                      projector=mods["projector"], llm_backbone=mods["llm"], action_model=mods["action"],
                      schedule=schedule, noise=noise_for(index).to(dtype),
                      action_norm_stats=stats[UNNORM_KEY]["action"], space_token_id=tok.token_to_id("▁"),
                      cfg_scale=CFG_SCALE, variant=variant, trace=trace)
    trace["pixel_values"] = torch.cat([pv["dino"], pv["siglip"]], dim=0)
    return trace


def clone_models(mods, dtype=None):
    out = {k: copy.deepcopy(v) for k, v in mods.items()}
    if dtype is not None:
        out = {k: v.to(dtype) for k, v in out.items()}
    return out


def variant_models(mods, kind):
    """Deep copies with one convention changed."""
    m = clone_models(mods)
    vb, net, llm = m["vision"], m["action"].net, m["llm"].llm
    if kind == "readout_depth1":
        vb.readout_from_end = {"dino": 1, "siglip": 1}
    elif kind == "readout_last_norm":
        vb.readout_from_end = {"dino": 1, "siglip": 1}
        vb.readout_norm = True
    elif kind == "siglip_first":
        vb.siglip_first = True
    elif kind == "no_layerscale":
        with torch.no_grad():
            for blk in vb.dino_featurizer.blocks:
                blk.ls1.gamma.fill_(1.0)
                blk.ls2.gamma.fill_(1.0)
    elif kind == "no_final_norm":
        llm.model.norm = nn.Identity()
    elif kind == "rms_eps_1e-6":
        for mod in llm.modules():
            if isinstance(mod, LlamaRMSNorm):
                mod.variance_epsilon = 1e-6
    elif kind == "dit_gelu_exact":
        for blk in net.blocks:
            blk.mlp.act = nn.GELU()
    elif kind == "t_sin_first":
        net.t_embedder.sin_first = True
    elif kind == "cfg_swap":
        net.cfg_swap = True
    elif kind == "dit_ln_eps_1e-5":
        for mod in net.modules():
            if isinstance(mod, nn.LayerNorm):
                mod.eps = 1e-5
    elif kind == "no_pos_embed":
        with torch.no_grad():
            net.positional_embedding.zero_()
    else:
        raise ValueError(kind)
    return m


# Tolerances suggested for the Rust parity tests (max abs; see README.md). They sit well
# above the float32-vs-float64 round-off of this reference (meta.json).
TOLERANCES_F32 = {"pixel_values": 1e-6, "vision.features": 1e-4, "projector.out": 5e-5, "llm.hidden_last": 1e-4,
                  "cognition": 5e-5, "dit.eps_cond.first": 5e-5, "dit.eps_uncond.first": 5e-5,
                  "dit.eps.first": 5e-5, "ddim.x": 1e-4, "actions.raw": 5e-5, "actions.normalized": 5e-5,
                  "actions": 5e-5, "ensemble": 5e-5}

# (label, model variant, pipeline variant, tensor that must move by > 1e-3, or None = informational)
SELF_CHECKS = [
    ("bidirectional instead of causal LLM attention", None, {"bidirectional": True}, "actions.raw"),
    ("cognition from the position before last", None, {"cognition_before_last": True}, "actions.raw"),
    ("no final RMSNorm before the cognition readout", "no_final_norm", {}, "actions.raw"),
    ("exact (erf) GELU instead of tanh GELU in the DiT MLP", "dit_gelu_exact", {}, "actions.raw"),
    ("[sin, cos] instead of [cos, sin] timestep embedding", "t_sin_first", {}, "actions.raw"),
    ("CFG halves swapped (eps_c + s*(eps_u - eps_c))", "cfg_swap", {}, "actions.raw"),
    ("eps_net used directly instead of re-derived from x0 (informational)", None, {"eps_direct": True}, None),
    ("ViT readout block depth-1 instead of depth-2", "readout_depth1", {}, "actions.raw"),
    ("DINO normalisation bf16-rounded (OFT's) instead of full precision", None, {"dino_bf16_norm": True},
     "actions.raw"),
    ("prompt not lower-cased (obs0, obs2)", None, {"no_lower": True}, "actions.raw"),
    # additional conventions a port can get wrong
    ("last block + final norm (both towers)", "readout_last_norm", {}, "actions.raw"),
    ("SigLIP features first in the concat", "siglip_first", {}, "actions.raw"),
    ("LayerScale ignored (DINO)", "no_layerscale", {}, "actions.raw"),
    ("patches before BOS instead of after", None, {"patches_first": True}, "actions.raw"),
    ("no [▁, </s>] suffix (cognition read at ':')", None, {"no_suffix": True}, "actions.raw"),
    ("no CFG (conditional eps only)", None, {"no_cfg": True}, "actions.raw"),
    ("DiT gets the spaced index 9..0 instead of 90..0", None, {"spaced_timesteps": True}, "actions.raw"),
    ("DiT positional embedding not added", "no_pos_embed", {}, "actions.raw"),
    ("aspect-preserving resize + centre crop (obs1 only)", None, {"resize_crop": True}, "actions.raw"),
    ("torch bicubic (a=-0.75) without antialias (obs1, obs2)", None, {"resize_torch_bicubic": True},
     "actions.raw"),
    ("actions un-normalised without the mask", None, {"unnorm_no_mask": True}, "actions"),
    ("gripper not binarised", None, {"no_gripper_binarize": True}, "actions"),
    ("+1e-8 in the un-normalisation (OFT's formula; informational)", None, {"unnorm_eps": 1e-8}, None),
    ("PyTorch CPU sqrt instead of correctly rounded (informational)", None, {"sqrt": "torch"}, None),
    ("Llama RMSNorm eps 1e-6 instead of 1e-5 (informational)", "rms_eps_1e-6", {}, None),
    ("DiT LayerNorm eps 1e-5 instead of 1e-6 (informational)", "dit_ln_eps_1e-5", {}, None),
]
OBS_TENSORS = ["pixel_values", "vision.features", "projector.out", "llm.hidden_last", "cognition", "noise",
               "dit.eps_cond.first", "dit.eps_uncond.first", "dit.eps.first", "ddim.x", "actions.raw",
               "actions.normalized", "actions"]
DELTA_COLS = ["vision.features", "projector.out", "llm.hidden_last", "cognition", "dit.eps.first", "actions.raw",
              "actions"]


def t64(x):
    return torch.as_tensor(np.asarray(x) if not torch.is_tensor(x) else x).to(torch.float64)


def maxabs(a, b):
    return float((t64(a) - t64(b)).abs().max())


def dit_statistics(tr, tr_uncond):
    eps, xt = t64(tr["dit.eps.first"]).flatten(), t64(tr["noise"]).flatten()
    corr = float(torch.corrcoef(torch.stack([eps, xt]))[0, 1])
    raw = t64(tr["actions.raw"])
    return {
        "corr_eps_first_vs_xT": corr,
        "max_abs_eps_cond_minus_uncond_first": maxabs(tr["dit.eps_cond.first"], tr["dit.eps_uncond.first"]),
        "actions_raw_std": float(raw.std()),
        "actions_raw_max_abs": float(raw.abs().max()),
        "share_inside_unit_interval_dims0to5": float((raw[:, :6].abs() < 1).double().mean()),
        "share_inside_unit_interval_all": float((raw.abs() < 1).double().mean()),
        "gripper_raw_at_least_0.5": int((raw[:, 6] >= 0.5).sum()),
        "gripper_raw_below_0.5": int((raw[:, 6] < 0.5).sum()),
        "gripper_raw_min_distance_to_0.5": float((raw[:, 6] - 0.5).abs().min()),
        "ddim_x_max_abs": float(t64(tr["ddim.x"]).abs().max()),
        "uncondition_as_cognition_actions_raw_max_abs_delta": maxabs(tr_uncond["actions.raw"], tr["actions.raw"]),
        "uncondition_as_cognition_actions_max_abs_delta": maxabs(tr_uncond["actions"], tr["actions"]),
    }


# ---------------------------------------------------------------- checks of the written files
def check_checkpoint(path, ref_model, cfg, base_vocab, pad_id, rows):
    ck = torch.load(path, map_location="cpu", weights_only=True)
    assert list(ck.keys()) == ["model"]
    assert list(ck["model"].keys()) == [k for k, _ in MODULE_KEYS], list(ck["model"].keys())
    for key, sd in ck["model"].items():
        assert type(sd) is collections.OrderedDict, type(sd)
        assert not hasattr(sd, "_metadata"), key
        assert list(sd.keys()) == list(ref_model[key].keys())
        for k, t in sd.items():
            assert t.dtype == torch.float32 and t.is_contiguous(), k
            assert torch.equal(t, ref_model[key][k]), k
    # rebuild every module from config.json alone and load strictly
    timm_args = cfg["timm_model_args"]
    vb = pm.DinoSigLIPViTBackbone(DINO_ID, SIGLIP_ID, timm_args)
    vb.load_state_dict(ck["model"]["vision_backbone"], strict=True)
    proj = pm.FusedMLPProjector(vb.embed_dim, cfg["text_config"]["hidden_size"])
    proj.load_state_dict(ck["model"]["projector"], strict=True)
    tc = cfg["text_config"]
    lc = LlamaConfig(**{k: tc[k] for k in ("hidden_size", "intermediate_size", "num_hidden_layers",
                                           "num_attention_heads", "num_key_value_heads", "rms_norm_eps",
                                           "rope_theta", "max_position_embeddings", "vocab_size", "hidden_act",
                                           "pad_token_id", "bos_token_id", "eos_token_id",
                                           "tie_word_embeddings")}, attn_implementation="eager")
    lb = pm.LLaMa2LLMBackbone(LlamaForCausalLM(lc))
    lb.load_state_dict(ck["model"]["llm_backbone"], strict=True)
    am = cfg["action_model_args"]
    act = cm.ActionModel(token_size=tc["hidden_size"], in_channels=cfg["action_dim"],
                         future_action_window_size=cfg["future_action_window_size"],
                         past_action_window_size=cfg["past_action_window_size"], **am)
    act.load_state_dict(ck["model"]["action_model"], strict=True)
    assert tc["vocab_size"] == rows and tc["pad_token_id"] == pad_id == base_vocab
    return ck


def check_tokenizer(tok_dir, tok_file, base_vocab):
    """CogACT's loader: AutoTokenizer(meta-llama) + add_special_tokens({"pad_token": "<PAD>"})."""
    from transformers import AutoTokenizer
    tmp = tempfile.mkdtemp()
    try:
        for fname in ("tokenizer.json", "tokenizer_config.json", "special_tokens_map.json"):
            shutil.copy(os.path.join(tok_dir, fname), tmp)
        hf = AutoTokenizer.from_pretrained(tmp, model_max_length=2048, padding_side="right")
        assert hf.pad_token is None
        hf.add_special_tokens({"pad_token": "<PAD>"})
        assert hf.pad_token_id == base_vocab and len(hf) == base_vocab + 1, (hf.pad_token_id, len(hf))
        # prismatic's check (base_llm.py): BOS prefixed by default, not otherwise
        assert hf("Test 123", add_special_tokens=True).input_ids[0] == hf.bos_token_id
        assert hf("Test 123", add_special_tokens=False).input_ids[0] != hf.bos_token_id
        notes = []
        for spec in OBS.values():
            prompt, enc = encode_prompt(tok_file, spec["prompt"])
            ids = hf(prompt, truncation=True).input_ids
            if ids != enc.ids:
                notes.append(f"AutoTokenizer ({type(hf).__name__}) differs on {prompt!r}: {ids} vs {enc.ids}")
        return type(hf).__name__, notes
    finally:
        shutil.rmtree(tmp)


def load_upstream(root):
    """Imports microsoft/CogACT's `action_model` package and `sim_cogact/adaptive_ensemble.py`."""
    root = os.path.abspath(root)
    sys.path.insert(0, root)
    am_pkg = importlib.import_module("action_model")
    am_mod = importlib.import_module("action_model.action_model")
    spec = importlib.util.spec_from_file_location("upstream_adaptive_ensemble",
                                                  os.path.join(root, "sim_cogact", "adaptive_ensemble.py"))
    ens = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ens)
    return am_pkg, am_mod, ens


class _IeeeSqrtTorch:
    def __getattr__(self, name):
        return getattr(torch, name)

    @staticmethod
    def sqrt(x):
        return torch.sqrt(x.double()).to(x.dtype) if x.dtype == torch.float32 else torch.sqrt(x)


def check_against_upstream(root, mods, results, schedule, ensemble_inputs, ensemble_out):
    am_pkg, am_mod, ens = load_upstream(root)
    report = {}
    # ActionModel built by upstream's own class, with a "DiT-Tiny" entry in its size table
    am_mod.DiT_models["DiT-Tiny"] = lambda **kw: am_mod.DiT(depth=DIT["depth"], hidden_size=DIT["hidden_size"],
                                                           num_heads=DIT["num_heads"], mlp_ratio=DIT["mlp_ratio"],
                                                           **kw)
    up = am_mod.ActionModel(token_size=LLM["hidden_size"], model_type="DiT-Tiny", in_channels=ACTION_DIM,
                            future_action_window_size=FUTURE_WINDOW, past_action_window_size=PAST_WINDOW).eval()
    up_sd = up.state_dict()
    ours = mods["action"].state_dict()
    assert list(up_sd.keys()) == list(ours.keys()), "DiT key names/order differ from upstream"
    shape_diffs = {k: (tuple(up_sd[k].shape), tuple(ours[k].shape)) for k in ours
                   if tuple(up_sd[k].shape) != tuple(ours[k].shape)}
    assert list(shape_diffs) == ["net.z_embedder.uncondition"], shape_diffs
    report["dit_keys_match_upstream"] = True
    report["dit_shape_differences_vs_upstream"] = {k: {"upstream": list(a), "fixture": list(b)}
                                                   for k, (a, b) in shape_diffs.items()}
    # upstream hard-codes uncondition (1, 4096) (§7.29); give it the checkpoint's shape, load strictly
    up.net.z_embedder.uncondition = nn.Parameter(torch.empty_like(ours["net.z_embedder.uncondition"]))
    up.load_state_dict(ours, strict=True)
    ddim = up.create_ddim(ddim_step=DDIM_STEPS)
    for name in ("alphas_cumprod", "alphas_cumprod_prev", "sqrt_recip_alphas_cumprod",
                 "sqrt_recipm1_alphas_cumprod", "betas"):
        assert np.array_equal(getattr(ddim, name), getattr(schedule, name)), name
    assert list(ddim.timestep_map) == list(schedule.timestep_map)
    gd = am_pkg.gaussian_diffusion
    saved_th = gd.th
    per_obs = {}
    try:
        for sqrt_mode, th in (("ieee", _IeeeSqrtTorch()), ("torch", torch)):
            gd.th = th
            for name, tr in results.items():
                noise = torch.cat([tr["noise"][None], tr["noise"][None]], 0)
                z = torch.cat([tr["cognition"][None], up.net.z_embedder.uncondition.unsqueeze(0)], 0)
                with torch.no_grad():
                    steps = [o["sample"] for o in ddim.ddim_sample_loop_progressive(
                        up.net.forward_with_cfg, noise.shape, noise=noise, clip_denoised=False,
                        model_kwargs=dict(z=z, cfg_scale=CFG_SCALE), progress=False, device=noise.device, eta=0.0)]
                xs = torch.stack([noise[0]] + [s[0] for s in steps])
                if sqrt_mode == "ieee":
                    assert torch.equal(xs, tr["ddim.x"]), f"{name}: DDIM differs from upstream (ieee sqrt)"
                    per_obs[name] = "bit-identical"
                else:
                    per_obs[name + ".torch_cpu_sqrt_max_abs"] = maxabs(xs, tr["ddim.x"])
    finally:
        gd.th = saved_th
    report["ddim_x_vs_upstream"] = per_obs
    # the adaptive ensemble
    for K in ENSEMBLE_HORIZONS:
        e = ens.AdaptiveEnsembler(K, ENSEMBLE_ALPHA)
        for step, a in enumerate(ensemble_inputs):
            out = e.ensemble_action(a)
            assert np.array_equal(out, ensemble_out[f"ensemble.k{K}.step{step}"]), (K, step)
    report["ensemble_vs_upstream"] = "bit-identical"
    return report


# ---------------------------------------------------------------- main
def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--upstream", help="root of a microsoft/CogACT checkout (optional cross-check)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    versions = {"python": sys.version.split()[0], "torch": torch.__version__, "torchvision": torchvision.__version__,
                "timm": timm.__version__, "transformers": transformers.__version__,
                "tokenizers": tokenizers_pkg.__version__, "safetensors": safetensors_pkg.__version__,
                "pillow": PIL.__version__, "numpy": np.__version__}
    print("versions:", versions)

    # Remove only what this script writes: fixtures/bad/ belongs to make_cogact_bad_checkpoints.py.
    for entry in OWN_OUTPUTS:
        p = os.path.join(OUT, entry)
        if os.path.isdir(p):
            shutil.rmtree(p)
    os.makedirs(OUT, exist_ok=True)

    tok, base_vocab, pad_id, rows = build_tokenizer()
    stats = dataset_statistics()
    mods = build_models(base_vocab, pad_id, rows)
    schedule = dfn.create_ddim(DDIM_STEPS)
    assert schedule.timestep_map == list(range(0, 100, 10))

    # ---- release directory
    rel = os.path.join(OUT, FIXTURE)
    os.makedirs(os.path.join(rel, "checkpoints"))
    cfg = config_json(rows, pad_id)
    write_json(os.path.join(rel, "config.json"), cfg)
    write_json(os.path.join(rel, "dataset_statistics.json"), stats)
    ck_path = os.path.join(rel, "checkpoints", CKPT_NAME)
    saved = save_checkpoint(ck_path, mods)

    # ---- tokenizer (outside the release directory, like meta-llama/Llama-2-7b-hf)
    tok_dir = os.path.join(OUT, "tokenizer")
    os.makedirs(tok_dir)
    tok.save(os.path.join(tok_dir, "tokenizer.json"))
    tcfg, special = tokenizer_side_files()
    write_json(os.path.join(tok_dir, "tokenizer_config.json"), tcfg)
    write_json(os.path.join(tok_dir, "special_tokens_map.json"), special)

    # ---- observations
    obs_dir = os.path.join(OUT, "obs")
    os.makedirs(obs_dir)
    for name, spec in OBS.items():
        fn = f"{name}_{CAMERA}.png"
        make_image(*spec["size"], spec["seed"]).save(os.path.join(obs_dir, fn))
        write_json(os.path.join(obs_dir, f"{name}.json"), {"images": [fn], "prompt": spec["prompt"]})

    # ---- the written files load back; the tokenizer agrees with transformers
    with open(os.path.join(rel, "config.json")) as f:
        cfg_back = json.load(f)
    check_checkpoint(ck_path, saved, cfg_back, base_vocab, pad_id, rows)
    tok_file = Tokenizer.from_file(os.path.join(tok_dir, "tokenizer.json"))
    hf_class, tok_notes = check_tokenizer(tok_dir, tok_file, base_vocab)
    print(f"AutoTokenizer class {hf_class}; " + ("; ".join(tok_notes) if tok_notes else "agrees on all prompts"))
    space_id = tok_file.token_to_id("▁")

    # ---- the upstream transform is the plain PIL pipeline with full-precision constants
    vb = mods["vision"]
    assert vb.data_cfgs[0]["mean"] == FULL_NORM[0][0] and vb.data_cfgs[0]["std"] == FULL_NORM[0][1]
    assert vb.data_cfgs[1]["mean"] == FULL_NORM[1][0] and vb.data_cfgs[1]["std"] == FULL_NORM[1][1]
    for name in OBS:
        _, img = load_obs(obs_dir, name)
        a, b = vb.image_transform(img), manual_preprocess(img, FULL_NORM)
        assert all(torch.equal(a[k], b[k]) for k in a), name

    # ---- reference outputs
    edir = os.path.join(OUT, "expected", FIXTURE)
    os.makedirs(edir)
    mods64 = clone_models(mods, torch.float64)
    results, meta_obs, dit_stats = {}, {}, {}
    for index, name in enumerate(OBS):
        obs, img = load_obs(obs_dir, name)
        with torch.no_grad():
            tr = run_reference(mods, obs, img, index, tok_file, stats, schedule)
            tr64 = run_reference(mods64, obs, img, index, tok_file, stats, schedule, dtype=torch.float64)
            tr_u = run_reference(mods, obs, img, index, tok_file, stats, schedule,
                                 variant={"uncondition_as_cognition": True})
        results[name] = tr
        out = {"tokens.ids": tr["tokens.ids"].to(torch.int64).contiguous()}
        for k in OBS_TENSORS:
            t = tr[k]
            if k == "cognition":
                t = t.reshape(1, -1)
            out[k] = torch.as_tensor(t).to(torch.float32).contiguous()
        assert out["cognition"].shape == (1, LLM["hidden_size"])
        assert torch.equal(out["cognition"][0], out["llm.hidden_last"][-1])
        assert out["ddim.x"].shape == (DDIM_STEPS + 1, FUTURE_WINDOW + 1, ACTION_DIM)
        assert torch.equal(out["ddim.x"][-1], out["actions.raw"])
        save_file(out, os.path.join(edir, f"{name}.safetensors"), metadata={"format": "pt"})
        roundoff = {k: maxabs(tr[k], tr64[k]) for k in OBS_TENSORS if k not in ("pixel_values", "noise")}
        prompt, enc = encode_prompt(tok_file, obs["prompt"])
        ids = tr["tokens.ids"].tolist()
        n_text = len(ids) - 1
        meta_obs[name] = {
            "instruction": obs["prompt"], "prompt": prompt, "image_size_wh": list(OBS[name]["size"]),
            "token_ids": ids, "tokens": [tok_file.id_to_token(i) for i in ids],
            "seq_len": tr["seq_len"], "num_text_tokens_after_bos": n_text,
            "noise": f"torch.randn(1, 16, 7, generator=torch.Generator().manual_seed({NOISE_SEED + index}))",
            "f32_vs_f64_max_abs": roundoff,
            "max_abs": {k: float(t64(tr[k]).abs().max()) for k in OBS_TENSORS},
        }
        assert tr["seq_len"] == 1 + 256 + n_text
        dit_stats[name] = dit_statistics(tr, tr_u)
        print(f"{name}: S={tr['seq_len']} ids={ids}")
        print("   f32-vs-f64: " + ", ".join(f"{k} {v:.1e}" for k, v in roundoff.items()))
        print("   DiT: " + ", ".join(f"{k} {v:.3g}" for k, v in dit_stats[name].items()))

    # ---- adaptive ensemble over the three stored (f32) chunks, in float64 numpy
    ens_inputs = [results[n]["actions"].numpy().astype(np.float32).astype(np.float64) for n in OBS]
    ens_out, ens_out_f64in = {}, {}
    for K in ENSEMBLE_HORIZONS:
        e, e2 = pm.AdaptiveEnsembler(K, ENSEMBLE_ALPHA), pm.AdaptiveEnsembler(K, ENSEMBLE_ALPHA)
        for step, (a, n) in enumerate(zip(ens_inputs, OBS)):
            ens_out[f"ensemble.k{K}.step{step}"] = e.ensemble_action(a)
            ens_out_f64in[f"ensemble.k{K}.step{step}"] = e2.ensemble_action(results[n]["actions"].numpy())
    save_file({k: torch.from_numpy(v.astype(np.float32)).contiguous() for k, v in ens_out.items()},
              os.path.join(edir, "ensemble.safetensors"), metadata={"format": "pt"})
    ens_meta = {
        "alpha": ENSEMBLE_ALPHA, "horizons": list(ENSEMBLE_HORIZONS), "inputs": "actions of obs0, obs1, obs2 "
        "(the stored float32 values, as float64), fed in that order to a fresh AdaptiveEnsembler per horizon",
        "max_abs": {k: float(np.abs(v).max()) for k, v in ens_out.items()},
        "f64_actions_as_inputs_max_abs_delta": max(float(np.abs(ens_out[k] - ens_out_f64in[k]).max())
                                                   for k in ens_out),
    }

    # ---- self-check: deliberate mistakes
    print("\nself-check: max |delta| over the 3 observations")
    print(f"  {'mistake':<66} " + " ".join(f"{c[:11]:>11}" for c in DELTA_COLS))
    table, failures = [], []
    for label, mkind, var, must in SELF_CHECKS:
        m = variant_models(mods, mkind) if mkind else mods
        delta = {c: None for c in DELTA_COLS}
        for index, name in enumerate(OBS):
            obs, img = load_obs(obs_dir, name)
            with torch.no_grad():
                tr = run_reference(m, obs, img, index, tok_file, stats, schedule, variant=var)
            ref = results[name]
            for c in DELTA_COLS:
                if tr.get(c) is None:
                    continue
                if tuple(t64(tr[c]).shape) == tuple(t64(ref[c]).shape):
                    d = maxabs(tr[c], ref[c])
                    delta[c] = d if delta[c] is None else max(delta[c], d)
        ok = True if must is None else (delta[must] is not None and delta[must] > 1e-3)
        table.append({"mistake": label, "max_abs_delta": delta, "asserted_on": must,
                      "note": "null = the tensor's shape changed in every observation"})
        print(f"  {label:<66} " + " ".join(f"{d:11.2e}" if d is not None else f"{'(shape)':>11}"
                                            for d in (delta[c] for c in DELTA_COLS))
              + ("" if ok else "   <-- FAIL"))
        if not ok:
            failures.append(label)

    upstream_report = None
    if args.upstream:
        upstream_report = check_against_upstream(args.upstream, mods, results, schedule, ens_inputs, ens_out)
        print("upstream cross-check:", json.dumps(upstream_report))

    meta = {
        "fixture": FIXTURE, "versions": versions,
        "tokenizer": {"base_vocab": base_vocab, "pad_id": pad_id, "embedding_rows": rows, "space_id": space_id,
                      "autotokenizer_class": hf_class, "autotokenizer_notes": tok_notes},
        "unnorm_key": UNNORM_KEY, "cfg_scale": CFG_SCALE, "ddim_steps": DDIM_STEPS,
        "ddim_model_timesteps": list(reversed(schedule.timestep_map)),
        "obs": meta_obs, "dit_statistics": dit_stats, "ensemble": ens_meta,
        "self_check": table, "suggested_tolerances_max_abs": TOLERANCES_F32,
        # the files do not depend on --upstream; its report is printed and quoted in README.md
        "upstream_cross_check": "run tools/make_cogact_fixture.py --upstream <CogACT checkout> (see README.md)",
    }
    write_json(os.path.join(edir, "meta.json"), meta)
    assert not failures, f"self-check: these mistakes are not visible: {failures}"
    print(f"\nbase vocab {base_vocab}, <PAD> {pad_id}, embedding rows {rows}, '▁' id {space_id}")
    print("done:", OUT)


if __name__ == "__main__":
    main()
