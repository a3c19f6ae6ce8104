#!/usr/bin/env python3
"""Writes a TINY π0.5 checkpoint in the exact LeRobot layout, plus reference outputs computed
by LeRobot's own π0.5 implementation (``lerobot.policies.pi05``), for the Rust parity tests.

Rerun (from the repository root; Python >= 3.12 with ``lerobot==0.6.1`` and what its π0.5
policy imports: torch 2.11, transformers 5.5, safetensors, numpy, pillow)::

    python3 tools/make_pi05_fixture.py

(Where the machine's Python is older, a Debian trixie ``debootstrap`` chroot with
``python3 -m venv`` and ``pip install lerobot==0.6.1 transformers==5.5.*`` runs it
unchanged.) It rewrites ``adapters/pi05/tests/fixtures/`` (except ``README.md``) completely.

What it writes:

- ``tiny-pi05/``: what ``PI05Policy.save_pretrained`` and the processors'
  ``save_pretrained`` write — ``config.json`` (``PI05Config``; plus the ``ecovla_sizes``
  extension key, since LeRobot only names the full-size variants), ``model.safetensors``
  (f32), ``policy_preprocessor*.json`` / ``policy_postprocessor*.json`` and the quantile
  normalizer ``…normalizer_processor.safetensors`` files — and ``tokenizer.json``, a
  PaliGemma-shaped BPE tokenizer (the real one comes from the hub, out of reach here).
- ``obs/obs{0,1}.json`` + PNGs: obs0 has two of the three cameras (the third is masked),
  with non-square images so ``resize_with_pad`` pads; obs1 has all three.
- ``obs/noise{0,1}.safetensors``: the initial noise ``x_1`` (``noise``, ``[1, 50, 32]``).
- ``expected/obs{0,1}.safetensors``: ``tokens.ids`` and ``tokens.mask`` (the padded
  prompt), ``vision.features`` and ``projector.out`` (present cameras only, in camera
  order), ``prefix.kv.layer{0,L-1}.{k,v}`` (post-RoPE, valid prefix positions only,
  ``[tokens, head_dim]``), ``expert.velocity.step0`` (``[50, 32]``),
  ``actions.normalized`` and ``actions`` (``[50, 7]``); ``expected/meta.json`` holds the
  prompts as tokenized (obs0's is longer than ``tokenizer_max_length`` and is truncated, as
  LeRobot's tokenizer step does) and the number of valid prefix positions. (LeRobot's π0.5
  runs in float32 only — its time embedding is cast to the float32 timestep — so there is
  no float64 re-run.)

How the reference is computed: the real ``PI05Policy`` of LeRobot (float32, eager attention,
one thread), its real pre- and post-processor pipelines (rename, batch, quantile normalize,
state discretization into the prompt, tokenization padded to ``tokenizer_max_length``;
unnormalize). Only the sizes are made small: ``get_gemma_config`` answers tiny Gemma towers
(8 heads and one K/V head, as LeRobot's attention code requires), and the SigLIP config and
the vocabulary are shrunk where ``PaliGemmaWithExpertModel`` builds its HF configs. Every
parameter is then redrawn from a generator seeded by ``SEED + crc32(name)`` (LeRobot
initializes the adaRMS ``dense`` layers to zero, which would leave scale/shift/gate
untested). Intermediates are read with forward hooks (vision tower, projector) and by
wrapping ``denoise_step`` (the prefix K/V cache it receives, the first velocity).

Determinism: safetensors metadata is only what LeRobot writes; JSON has sorted keys.
"""

import json
import math
import os
import shutil
import zlib
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file

torch.set_num_threads(1)
torch.use_deterministic_algorithms(True)

from lerobot.configs import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.pi05 import modeling_pi05  # noqa: E402
from lerobot.policies.pi05.configuration_pi05 import PI05Config  # noqa: E402
from lerobot.policies.pi05.modeling_pi05 import PI05Policy  # noqa: E402
from lerobot.policies.pi05 import processor_pi05  # noqa: E402
from lerobot.processor import TokenizerProcessorStep  # noqa: E402
from transformers import PreTrainedTokenizerFast  # noqa: E402

SEED = 20261213
ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "adapters/pi05/tests/fixtures"
CKPT = OUT / "tiny-pi05"

# The tiny sizes (the structure of gemma_2b / gemma_300m / So400m, small numbers).
PREFIX = dict(width=64, depth=3, mlp_dim=96, num_heads=8, num_kv_heads=1, head_dim=8)
EXPERT = dict(width=32, depth=3, mlp_dim=48, num_heads=8, num_kv_heads=1, head_dim=8)
VISION = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=40)
VOCAB = 512
IMAGE = 56  # 4x4 patches of 14
MAX_TOKENS = 48
CAMERAS = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]
STATE_DIM = 8
ACTION_DIM = 7
CHUNK = 50


# --- tiny sizes, injected where LeRobot builds its configs -----------------------------------
def tiny_gemma_config(variant):
    sizes = {"gemma_2b": PREFIX, "gemma_300m": EXPERT}[variant]
    return modeling_pi05.GemmaConfig(**sizes)


modeling_pi05.get_gemma_config = tiny_gemma_config
_PaliGemma = modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma
_Expert = modeling_pi05.PiGemmaForCausalLM


def tiny_paligemma(config):
    for k, v in VISION.items():
        setattr(config.vision_config, k, v)
    config.vision_config.projection_dim = PREFIX["width"]
    config.text_config.vocab_size = VOCAB
    config._vocab_size = VOCAB  # noqa: SLF001
    config.image_token_index = VOCAB
    return _PaliGemma(config=config)


def tiny_expert(config):
    config.vocab_size = VOCAB
    return _Expert(config=config)


modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma = tiny_paligemma
modeling_pi05.PiGemmaForCausalLM = tiny_expert


# --- the tokenizer ---------------------------------------------------------------------------
WORDS = ["Task", "State", "Action", "pick", "up", "the", "red", "block", "and", "place",
         "it", "in", "bowl", "open", "drawer", "put", "blue", "cup", "on", "plate"]


def tokenizer_json():
    """PaliGemma-shaped: <pad>=0 <eos>=1 <bos>=2 <unk>=3 <mask>=4, byte fallback tokens,
    ``▁``, printable ASCII, whole-word merges (``▁`` prefixed), filler to VOCAB; normalizer
    " " -> "▁", no pre-tokenizer, ``<bos> $A``."""
    vocab = {}

    def push(t):
        vocab.setdefault(t, len(vocab))

    for s in ["<pad>", "<eos>", "<bos>", "<unk>", "<mask>"]:
        push(s)
    for b in range(256):
        push(f"<0x{b:02X}>")
    push("\u2581")
    for c in range(33, 127):
        push(chr(c))
    merges = []
    for i, w in enumerate(WORDS):
        parts = list(w) if i == 0 else ["\u2581"] + list(w)
        acc = parts[0]
        for p in parts[1:]:
            nxt = acc + p
            if nxt not in vocab:
                merges.append([acc, p])
                push(nxt)
            acc = nxt
    i = 0
    while len(vocab) < VOCAB:
        push(f"<unused{i}>")
        i += 1
    special = lambda i, c: {"id": i, "content": c, "single_word": False, "lstrip": False,  # noqa: E731
                            "rstrip": False, "normalized": False, "special": True}
    bos = {"SpecialToken": {"id": "<bos>", "type_id": 0}}
    return {
        "version": "1.0", "truncation": None, "padding": None,
        "added_tokens": [special(0, "<pad>"), special(1, "<eos>"), special(2, "<bos>"),
                         special(3, "<unk>"), special(4, "<mask>")],
        "normalizer": {"type": "Replace", "pattern": {"String": " "}, "content": "\u2581"},
        "pre_tokenizer": None,
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [bos, {"Sequence": {"id": "A", "type_id": 0}}],
            "pair": [bos, {"Sequence": {"id": "A", "type_id": 0}},
                     {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {"<bos>": {"id": "<bos>", "ids": [2], "tokens": ["<bos>"]}},
        },
        "decoder": {"type": "Sequence", "decoders": [
            {"type": "Replace", "pattern": {"String": "\u2581"}, "content": " "},
            {"type": "ByteFallback"}, {"type": "Fuse"}]},
        "model": {"type": "BPE", "dropout": None, "unk_token": "<unk>",
                  "continuing_subword_prefix": None, "end_of_word_suffix": None,
                  "fuse_unk": True, "byte_fallback": True, "ignore_merges": False,
                  "vocab": vocab, "merges": merges},
    }


# --- the policy ------------------------------------------------------------------------------
def make_config():
    visual = {f"observation.images.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, IMAGE, IMAGE))
              for c in CAMERAS}
    return PI05Config(
        dtype="float32",
        device="cpu",
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        image_resolution=(IMAGE, IMAGE),
        tokenizer_max_length=MAX_TOKENS,
        input_features={**visual,
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
    )


def randomize(model):
    """Every parameter from N(0, std) seeded by its name: matrices 1/sqrt(fan_in), biases
    and norm weights 0.1, the adaRMS dense layers 0.3/sqrt(fan_in) so the modulation stays
    moderate."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            g = torch.Generator().manual_seed(SEED + zlib.crc32(name.encode()))
            if p.dim() >= 2:
                fan_in = math.prod(p.shape[1:])
                std = 1.0 / math.sqrt(fan_in)
                if "layernorm.dense" in name or name.endswith("norm.dense.weight"):
                    std *= 0.3
                if "embed_tokens" in name or "lm_head" in name:
                    std = 0.5
            else:
                std = 0.1
            p.copy_(torch.randn(p.shape, generator=g, dtype=torch.float64).to(p.dtype) * std)


def dataset_stats():
    g = np.random.default_rng(SEED)
    q01_s = g.uniform(-1.0, 0.0, STATE_DIM).astype(np.float32)
    q99_s = q01_s + g.uniform(0.5, 2.0, STATE_DIM).astype(np.float32)
    q01_a = g.uniform(-0.5, 0.0, ACTION_DIM).astype(np.float32)
    q99_a = q01_a + g.uniform(0.2, 1.0, ACTION_DIM).astype(np.float32)
    stat = lambda lo, hi: {"q01": torch.from_numpy(lo), "q99": torch.from_numpy(hi),  # noqa: E731
                           "mean": torch.from_numpy((lo + hi) / 2),
                           "std": torch.from_numpy((hi - lo) / 4),
                           "min": torch.from_numpy(lo - 0.1), "max": torch.from_numpy(hi + 0.1)}
    return {"observation.state": stat(q01_s, q99_s), "action": stat(q01_a, q99_a)}


# --- observations ----------------------------------------------------------------------------
def make_image(w, h, seed):
    g = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([(x * 255 // max(w - 1, 1)), (y * 255 // max(h - 1, 1)),
                     ((x + y) * 127 // max(w + h - 2, 1))], axis=-1)
    noise = g.integers(0, 64, size=(h, w, 3))
    return np.clip(base + noise, 0, 255).astype(np.uint8)


OBSERVATIONS = [
    # obs0: two of three cameras, non-square (padding), one larger than the model size.
    {"cameras": {"base_0_rgb": (80, 60), "left_wrist_0_rgb": (40, 48)},
     "state": [0.1, -0.5, 0.3, 0.9, -0.2, 0.0, 0.45, -0.75],
     "prompt": "pick up the red block and place it in the bowl"},
    # obs1: all three cameras, the model size exactly for one.
    {"cameras": {"base_0_rgb": (56, 56), "left_wrist_0_rgb": (70, 42), "right_wrist_0_rgb": (30, 30)},
     "state": [-0.9, 0.2, 0.7, -0.1, 0.35, 0.6, -0.4, 0.05],
     "prompt": "  open_the drawer\n"},
]


class Recorder:
    """Wraps ``denoise_step`` and hooks the vision tower and the projector."""

    def __init__(self, model):
        self.model = model
        self.vision, self.projected, self.calls = [], [], []
        inner = model.paligemma_with_expert.paligemma.model
        inner.vision_tower.register_forward_hook(
            lambda m, i, o: self.vision.append(o.last_hidden_state.detach().clone()))
        inner.multi_modal_projector.register_forward_hook(
            lambda m, i, o: self.projected.append(o.detach().clone()))
        original = model.denoise_step

        def recording(prefix_pad_masks, past_key_values, x_t, timestep):
            v = original(prefix_pad_masks=prefix_pad_masks, past_key_values=past_key_values,
                         x_t=x_t, timestep=timestep)
            if not self.calls:
                kv = [(layer.keys.detach().clone(), layer.values.detach().clone())
                      for layer in past_key_values.layers]
                self.calls.append({"mask": prefix_pad_masks.clone(), "kv": kv, "v": v.clone()})
            return v

        model.denoise_step = recording

    def clear(self):
        self.vision.clear()
        self.projected.clear()
        self.calls.clear()


def main():
    if OUT.exists():
        for p in OUT.iterdir():
            if p.name != "README.md":
                shutil.rmtree(p) if p.is_dir() else p.unlink()
    (OUT / "obs").mkdir(parents=True, exist_ok=True)
    (OUT / "expected").mkdir(parents=True, exist_ok=True)

    config = make_config()
    policy = PI05Policy(config)
    policy.eval()
    randomize(policy)
    policy.save_pretrained(CKPT)
    cfg_json = json.loads((CKPT / "config.json").read_text())
    cfg_json["ecovla_sizes"] = {
        "vision": {"hidden": VISION["hidden_size"], "layers": VISION["num_hidden_layers"],
                   "heads": VISION["num_attention_heads"], "intermediate": VISION["intermediate_size"]},
        "prefix": {"hidden": PREFIX["width"], "layers": PREFIX["depth"], "heads": PREFIX["num_heads"],
                   "intermediate": PREFIX["mlp_dim"], "head_dim": PREFIX["head_dim"]},
        "expert": {"hidden": EXPERT["width"], "layers": EXPERT["depth"], "heads": EXPERT["num_heads"],
                   "intermediate": EXPERT["mlp_dim"], "head_dim": EXPERT["head_dim"]},
        "vocab": VOCAB,
    }
    (CKPT / "config.json").write_text(json.dumps(cfg_json, indent=2, sort_keys=True) + "\n")
    tok_path = CKPT / "tokenizer.json"
    tok_path.write_text(json.dumps(tokenizer_json(), ensure_ascii=False, indent=1) + "\n")
    tokenizer = PreTrainedTokenizerFast(tokenizer_file=str(tok_path), bos_token="<bos>",
                                        eos_token="<eos>", pad_token="<pad>", unk_token="<unk>")

    # The pipeline names the hub tokenizer; hand its tokenizer step ours instead.
    def tokenizer_step(**kwargs):
        kwargs.pop("tokenizer_name", None)
        return TokenizerProcessorStep(tokenizer=tokenizer, **kwargs)

    processor_pi05.TokenizerProcessorStep = tokenizer_step
    pre, post = processor_pi05.make_pi05_pre_post_processors(config, dataset_stats=dataset_stats())
    pre.save_pretrained(CKPT)
    post.save_pretrained(CKPT)

    model = policy.model
    rec = Recorder(model)
    meta = {"observations": []}
    for n, o in enumerate(OBSERVATIONS):
        images, batch = [], {}
        for c, (w, h) in o["cameras"].items():
            img = make_image(w, h, SEED + n * 10 + CAMERAS.index(c))
            fname = f"obs{n}_{c}.png"
            Image.fromarray(img).save(OUT / "obs" / fname)
            images.append(fname)
            batch[f"observation.images.{c}"] = torch.from_numpy(img).permute(2, 0, 1).float() / 255.0
        batch["observation.state"] = torch.tensor(o["state"], dtype=torch.float32)
        batch["task"] = o["prompt"]
        # One entry per camera slot; null: the camera is absent (masked out).
        obs_images = [next((f for f in images if f"_{c}." in f), None) for c in CAMERAS]
        (OUT / "obs" / f"obs{n}.json").write_text(json.dumps(
            {"images": obs_images, "state": o["state"], "prompt": o["prompt"]}, indent=1) + "\n")

        noise = torch.randn((1, CHUNK, config.max_action_dim),
                            generator=torch.Generator().manual_seed(SEED + 100 + n))
        save_file({"noise": noise.contiguous()}, OUT / "obs" / f"noise{n}.safetensors")

        processed = pre(batch)
        rec.clear()
        with torch.no_grad():
            normalized = policy.predict_action_chunk(processed, noise=noise.clone())
        actions = post(normalized)
        tokens = processed["observation.language.tokens"][0]
        mask = processed["observation.language.attention_mask"][0]
        call = rec.calls[0]
        valid = call["mask"][0]
        present = [i for i, c in enumerate(CAMERAS) if c in o["cameras"]]
        # LeRobot embeds the present cameras first (in feature order), then the missing ones.
        vision = torch.cat([rec.vision[i][0] for i in range(len(present))])
        projected = torch.cat([rec.projected[i][0] for i in range(len(present))])
        out = {
            "tokens.ids": tokens.to(torch.int64),
            "tokens.mask": mask.to(torch.int64),
            "vision.features": vision,
            "projector.out": projected,
            "expert.velocity.step0": call["v"][0],
            "actions.normalized": normalized[0],
            "actions": actions[0],
        }
        last = len(call["kv"]) - 1
        for layer in (0, last):
            k, v = call["kv"][layer]
            out[f"prefix.kv.layer{layer}.k"] = k[0, 0][valid]
            out[f"prefix.kv.layer{layer}.v"] = v[0, 0][valid]
        save_file({k: t.contiguous() for k, t in out.items()}, OUT / "expected" / f"obs{n}.safetensors")
        text = tokenizer.decode(tokens[mask.bool()].tolist())
        meta["observations"].append({"prompt": o["prompt"], "prompt_text": text,
                                     "valid_prefix": int(valid.sum()),
                                     "cameras": [CAMERAS[i] for i in present]})

    (OUT / "expected" / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    print("wrote", OUT)


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    main()
