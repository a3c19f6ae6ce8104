#!/usr/bin/env python3
"""PyTorch eager fp32 reference for ecovla's mini bench configs, timed stage by stage.

For `configs/bench/openvla-oft-mini.toml` and `configs/bench/pi05-mini.toml` this builds a
random-weight PyTorch model with the dimensions and sequence layout ecovla runs for that
config, and times it against the ecovla binary on the same machine, alternating the two
round by round (ABBA order), under `torch.inference_mode()` with
`torch.set_num_threads(T)` equal to ecovla's worker threads (`[model] threads = T` in a
temporary copy of the config, `[pruning] method = "none"`: the dense step). It prints one
table per config — stage, ecovla ms, torch ms, ecovla / torch — with the thread count and
`lscpu`'s model line, and with `--json PATH` writes the same as JSON.

    /work/torch-venv/bin/python tools/bench_torch_reference.py \\
        --ecovla target/release/ecovla --threads 2 --rounds 15 --steps 3 --json torch-ref.json

What is taken from where:

- Dimensions: `ecovla run --json`'s `model.dims` (widths, layers, heads, K/V heads, head
  dim, MLP widths, patches per image, camera slots, chunk, action dim, Euler steps), plus
  the config's `[model.demo]` for what the report does not list (the ViT towers' depth,
  heads and MLP width). The script stops if the two disagree.
- Sequence layout: one `ecovla forward` on an observation shaped like the synthetic episode
  `ecovla run` uses (2 cameras at 224 × 224, an 8-dim state, its prompt "put the red block
  in the bowl"; `episode/src/synthetic.rs`): the token counts are read from the dump
  (`tokens.sequence` for OFT, the prefix K/V rows for π0.5), so the prompt length is the
  demo tokenizer's.
- ecovla's stage times: the per-step `latency_ms` of `ecovla run --json` (`vision`:
  preprocessing, vision towers, projector (and OFT's proprio token); `backbone`: the LLM /
  prefix pass; `expert`: the action head / flow-matching expert and un-normalization;
  `total`: the step), medians over the measured steps of a round (the first `--warmup`
  steps of each round are dropped), then the median over rounds. The ratio column is the
  median over rounds of each round's ecovla / torch (a round measures the two back to back,
  so a machine's drift over the run cancels better than in the ratio of the medians).

The stages and the upstream code each one mirrors:

OpenVLA-OFT (`docs/architectures.md#openvla-oft`):
  vision   per image, two timm `VisionTransformer`s (`huggingface/pytorch-image-models`,
           `timm/models/vision_transformer.py`): DINOv2 with a class token, 4 registers,
           LayerScale and `no_embed_class`, and SigLIP without a class token; patch 14 at
           224 px (256 patches). Prismatic reads both at block `depth − 2` without the final
           norm (`openvla/openvla`, `prismatic/models/backbones/vision/dinosiglip_vit.py`);
           ecovla computes only blocks `0 ..= depth − 2`, so the towers here are truncated
           to those blocks too. Features `[dino | siglip]` per patch, then the fused GELU
           MLP projector (`moojink/openvla-oft`, `prismatic/extern/hf/modeling_prismatic.py`,
           `PrismaticProjector`) and the proprio projector (`prismatic/models/projectors.py`,
           `ProprioProjector`: fc1 → GELU → fc2).
  llm      transformers' `LlamaDecoderLayer`s, `LlamaRotaryEmbedding` and final `LlamaRMSNorm`
           (`huggingface/transformers`, `src/transformers/models/llama/modeling_llama.py`)
           over `[BOS, patches, proprio, prompt, ▁, A·K zero vectors, STOP]`, bidirectional
           (SDPA with `is_causal=False`, what OFT's fork `moojink/transformers-openvla-oft`
           forces), no LM head.
  expert   the L1 regression head's `MLPResNet` (`moojink/openvla-oft`,
           `prismatic/models/action_heads.py`): LN → fc1 → ReLU, 2 × (x + ReLU(Linear(LN x))),
           LN → fc2, on the A·K hidden states reshaped to (K, A·D); then the un-normalization.
π0.5 (`docs/architectures.md#π05`):
  vision   per camera, transformers' `SiglipVisionModel` (`src/transformers/models/siglip/
           modeling_siglip.py`; every layer and the post-LayerNorm, tanh GELU, no head),
           then the PaliGemma projector `Linear` (`src/transformers/models/paligemma/
           modeling_paligemma.py`, `PaliGemmaMultiModalProjector`), unscaled.
  llm      the prefix: transformers' `GemmaDecoderLayer`s and `GemmaRotaryEmbedding`
           (`src/transformers/models/gemma/modeling_gemma.py`) over `[image tokens, text
           embeddings × √width]`, bidirectional, keeping every layer's post-RoPE K/V (what
           `huggingface/lerobot`, `src/lerobot/policies/pi05/modeling_pi05.py` caches with
           `use_cache=True`). No final norm: only the K/V are used.
  expert   plain torch, as LeRobot's `PI05Policy` / openpi's `gemma_pytorch.py`
           (`Physical-Intelligence/openpi`, `src/openpi/models_pytorch/`) run it: 10 Euler
           steps over the 50-token chunk; `action_in_proj`, per layer adaRMSNorm
           (`x̂·(1 + scale) + shift`, gated residuals), attention of the suffix's queries to
           `[prefix K/V ; own k/v]` with one K/V head (GQA), transformers' `GemmaMLP`
           (GeGLU-tanh), the final adaRMSNorm, `action_out_proj`, `x ← x + dt·v`; then the
           un-normalization. The adaRMS modulations depend on t only and are computed once
           per step time before timing, as ecovla does at load.

Weights are random (a speed reference); every op is fp32 on the CPU.

OpenMP wait policy: the PyPI torch wheel runs its intra-op threads on GNU OpenMP
(libgomp), whose idle workers spin before they sleep. On a machine whose cores are also
busy with other work (a shared 2-core VM with compilers running), a spinning worker holds
the core the worker it waits for needs, and torch at 2 threads ran 3–10× slower than at 1
thread (π0.5-mini's step 4.0–11.9 s against 0.9–1.1 s). The script therefore sets
`OMP_WAIT_POLICY=PASSIVE` before torch loads (`--omp-wait-policy active` or `inherit` to
change it; the JSON records the value). That only makes torch faster here, never ecovla.

Exit status: 0 on success, 2 on a usage error (no torch, a wrong binary path, an unknown
config), 1 when ecovla fails.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

try:
    import tomllib
except ImportError:  # Python < 3.11
    tomllib = None

REPO = Path(__file__).resolve().parent.parent
CONFIGS = {
    "openvla-oft-mini": "configs/bench/openvla-oft-mini.toml",
    "pi05-mini": "configs/bench/pi05-mini.toml",
}
ADAPTERS = ("openvla-oft", "pi05")
# The synthetic episode `ecovla run` steps through (`episode/src/synthetic.rs`, `standard`).
EPISODE_PROMPT = "put the red block in the bowl"
EPISODE_STATE_DIM = 8
EPISODE_CAMERAS = 2
IMAGE = 224
PATCH = 14
STAGES = ("vision", "llm", "expert", "total")
# ecovla's `latency_ms` key for each stage.
ECOVLA_KEYS = {"vision": "vision", "llm": "backbone", "expert": "expert", "total": "total"}
# The demo towers' defaults where `[model.demo]` leaves them out
# (`adapters/openvla-oft/src/demo.rs`, `adapters/pi05/src/demo.rs`, `DEMO_DIMS`).
OFT_VISION_DEFAULT = {"hidden": 32, "layers": 3, "heads": 2, "intermediate": 128}
PI05_VISION_DEFAULT = {"hidden": 32, "layers": 2, "heads": 4, "intermediate": 64}


class UsageError(Exception):
    """A problem with the command line or the environment (exit status 2)."""


class EcovlaError(Exception):
    """The ecovla binary failed (exit status 1)."""


# ---------------------------------------------------------------------------------------
# Command line, config and environment checks


def resolve_config(arg: str) -> tuple[str, Path, dict]:
    """`arg` is a known name or a path to a TOML config of a supported adapter."""
    if tomllib is None:
        raise UsageError("Python ≥ 3.11 is needed (tomllib)")
    if arg in CONFIGS:
        path = REPO / CONFIGS[arg]
        name = arg
    else:
        path = Path(arg)
        name = path.stem
        if not path.is_file():
            raise UsageError(
                f"unknown config `{arg}`: not one of {', '.join(CONFIGS)} and not a file"
            )
    try:
        cfg = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise UsageError(f"config {path}: {e}") from e
    model = cfg.get("model", {})
    adapter = model.get("adapter")
    if adapter not in ADAPTERS:
        raise UsageError(
            f"config {path}: adapter `{adapter}` has no PyTorch reference here "
            f"(supported: {', '.join(ADAPTERS)})"
        )
    if model.get("path"):
        raise UsageError(
            f"config {path}: `model.path` is set; the reference mirrors the built-in demo "
            "models (random weights, `[model.demo]` dimensions) only"
        )
    if model.get("device", "cpu") != "cpu":
        raise UsageError(f"config {path}: the reference is a CPU one; use a CPU config")
    return name, path, cfg


def check_binary(path: str) -> str:
    p = Path(path)
    if not p.is_file():
        raise UsageError(
            f"ecovla binary not found: {path} (build it with `cargo build --release`, or "
            "pass --ecovla PATH)"
        )
    if not os.access(p, os.X_OK):
        raise UsageError(f"ecovla binary is not executable: {path}")
    try:
        out = subprocess.run([str(p), "--version"], capture_output=True, text=True, timeout=60)
    except OSError as e:
        raise UsageError(f"cannot run the ecovla binary {path}: {e}") from e
    if out.returncode != 0 or "ecovla" not in (out.stdout + out.stderr).lower():
        raise UsageError(f"{path} does not look like the ecovla binary (`--version` failed)")
    return out.stdout.strip()


def import_torch():
    try:
        import torch  # noqa: F401
        import transformers  # noqa: F401
        import timm  # noqa: F401
    except ImportError as e:
        raise UsageError(
            f"cannot import {e.name or e}: this script needs torch, transformers and timm.\n"
            "  python3 -m venv /work/torch-venv && "
            "/work/torch-venv/bin/pip install torch transformers timm numpy\n"
            "  then run it with /work/torch-venv/bin/python"
        ) from e
    import torch
    import transformers
    import timm

    return torch, transformers, timm


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def toml_dump(d: dict, prefix: str = "") -> str:
    """Enough TOML for ecovla's configs: tables of scalars and arrays."""
    lines = []
    tables = []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {toml_value(v)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in tables:
        name = f"{prefix}.{k}" if prefix else k
        out += f"\n[{name}]\n" + toml_dump(v, name)
    return out


# `--isa avx2`: what caps each side at AVX2 + FMA on a CPU with more (AVX-512). ecovla
# reads `[model] isa`; torch reads these when it loads: ATen's own vectorized kernels
# (ATEN_CPU_CAPABILITY), oneDNN's JIT kernels (ONEDNN_MAX_CPU_ISA) and MKL's GEMMs
# (MKL_ENABLE_INSTRUCTIONS).
TORCH_AVX2_ENV = {
    "ATEN_CPU_CAPABILITY": "avx2",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
    "MKL_ENABLE_INSTRUCTIONS": "AVX2",
}


def dense_config(cfg: dict, threads: int, isa: str = "auto") -> str:
    """The config run dense (`method = "none"`) on `threads` workers, with the CPU
    kernels' instruction set `isa` (`auto`: the config's own)."""
    cfg = json.loads(json.dumps(cfg))  # deep copy
    cfg["model"]["threads"] = threads
    if isa != "auto":
        cfg["model"]["isa"] = isa
    cfg.setdefault("pruning", {})["method"] = "none"
    cfg.pop("tokens", None)  # no token reduction: the dense step
    return toml_dump(cfg)


def cpu_model_line() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=30).stdout
    except OSError:
        return "unknown (no lscpu)"
    fields = {}
    for line in out.splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            fields.setdefault(k.strip(), v.strip())
    model = fields.get("Model name", "unknown")
    return f"{model} (family {fields.get('CPU family', '?')}, model {fields.get('Model', '?')})"


# ---------------------------------------------------------------------------------------
# ecovla side


def write_png(path: Path, w: int, h: int, seed: int) -> None:
    """An RGB PNG of deterministic noise (no imaging library needed)."""
    x = seed * 2654435761 % 2**32
    rows = []
    for _ in range(h):
        row = bytearray(1 + 3 * w)  # filter byte 0
        for i in range(1, len(row)):
            x = (1103515245 * x + 12345) % 2**31
            row[i] = x >> 23
        rows.append(bytes(row))

    def chunk(t: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + t + data + struct.pack(">I", zlib.crc32(t + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"".join(rows)))
        + chunk(b"IEND", b"")
    )


def safetensors_shapes(path: Path) -> dict[str, list[int]]:
    b = path.read_bytes()
    (n,) = struct.unpack("<Q", b[:8])
    header = json.loads(b[8 : 8 + n])
    return {k: v["shape"] for k, v in header.items() if k != "__metadata__"}


def ecovla(binary: str, args: list[str], what: str) -> subprocess.CompletedProcess:
    out = subprocess.run([binary, *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise EcovlaError(
            f"`ecovla {' '.join(args)}` ({what}) failed with status {out.returncode}:\n"
            + (out.stderr or out.stdout).strip()
        )
    return out


def probe_layout(binary: str, config: Path, work: Path) -> dict[str, list[int]]:
    """One `ecovla forward` on an observation shaped like the synthetic episode."""
    images = []
    for c in range(EPISODE_CAMERAS):
        name = f"camera{c}.png"
        write_png(work / name, IMAGE, IMAGE, c + 1)
        images.append(name)
    obs = {"images": images, "state": [0.1] * EPISODE_STATE_DIM, "prompt": EPISODE_PROMPT}
    (work / "obs.json").write_text(json.dumps(obs))
    dump = work / "forward.safetensors"
    ecovla(
        binary,
        ["forward", "--config", str(config), "--obs", str(work / "obs.json"), "--dump", str(dump)],
        "the sequence-layout probe",
    )
    return safetensors_shapes(dump)


def ecovla_round(binary: str, config: Path, steps: int, warmup: int, work: Path) -> dict:
    out_json = work / "run.json"
    ecovla(
        binary,
        ["run", "--config", str(config), "--steps", str(steps + warmup), "--json", str(out_json)],
        "a timing round",
    )
    rec = json.loads(out_json.read_text())
    measured = rec["steps"][warmup:]
    if len(measured) < steps:
        raise EcovlaError(f"ecovla ran {len(rec['steps'])} steps, {steps + warmup} asked")
    if any(s.get("mode") != "dense" for s in measured):
        raise EcovlaError("ecovla ran a sparse step although the config is dense")
    times = {
        st: statistics.median(s["latency_ms"][ECOVLA_KEYS[st]] for s in measured)
        for st in STAGES
    }
    return {"times": times, "record": rec}


# ---------------------------------------------------------------------------------------
# Dimensions


def dims_dict(rec: dict) -> dict[str, int]:
    return {k: v for k, v in rec["model"]["dims"]}


def oft_dims(cfg: dict, rep: dict[str, int], shapes: dict[str, list[int]]) -> dict:
    demo = cfg["model"].get("demo", {})
    vision = {**OFT_VISION_DEFAULT, **demo.get("vision", {})}
    if vision["hidden"] != rep["dino_width"] or vision["hidden"] != rep["siglip_width"]:
        raise EcovlaError(
            f"tower widths: config {vision['hidden']}, ecovla {rep['dino_width']} / "
            f"{rep['siglip_width']}"
        )
    n_img = shapes["vision.features"][0] // rep["patches_per_image"]
    seq_tokens = shapes["tokens.sequence"][0]  # [BOS, prompt, ▁, A·K placeholders, STOP]
    prompt_ids = shapes["tokens.ids"][0]  # [BOS, prompt, ▁]
    proprio = "proprio.token" in shapes
    d = {
        "images": n_img,
        "patches": rep["patches_per_image"],
        "vit_width": vision["hidden"],
        "vit_depth": vision["layers"],
        "vit_heads": vision["heads"],
        "vit_mlp": vision["intermediate"],
        "hidden": rep["hidden"],
        "layers": rep["layers"],
        "heads": rep["heads"],
        "kv_heads": rep["kv_heads"],
        "head_dim": rep["head_dim"],
        "intermediate": rep["intermediate"],
        "vocab": rep["vocab_rows"],
        "proprio_dim": rep["proprio_dim"],
        "chunk": rep["chunk"],
        "action_dim": rep["action_dim"],
        "head_hidden": rep["head_hidden"],
        "head_blocks": 2,
        "prompt_ids": prompt_ids,
        "seq": seq_tokens + n_img * rep["patches_per_image"] + int(proprio),
    }
    if rep["head_dim"] * rep["heads"] != rep["hidden"]:
        raise EcovlaError("OFT's Llama needs head_dim · heads = hidden")
    if shapes["head.input"] != [d["chunk"], d["action_dim"] * d["hidden"]]:
        raise EcovlaError(f"head input {shapes['head.input']} is not (K, A·D)")
    # ecovla's last layer computes only the A·K rows the head reads.
    if shapes["llm.hidden_last"] != [d["chunk"] * d["action_dim"], d["hidden"]]:
        raise EcovlaError(f"last hidden rows {shapes['llm.hidden_last']} are not the A·K slice")
    return d


def pi05_dims(cfg: dict, rep: dict[str, int], shapes: dict[str, list[int]]) -> dict:
    demo = cfg["model"].get("demo", {})
    vision = {**PI05_VISION_DEFAULT, **demo.get("vision", {})}
    if (vision["hidden"], vision["layers"], vision["heads"]) != (
        rep["vision_hidden"],
        rep["vision_layers"],
        rep["vision_heads"],
    ):
        raise EcovlaError("the SigLIP tower's config and ecovla's report disagree")
    expert_cfg = demo.get("expert", {})
    n_img = rep["camera_slots"]
    seq = shapes["prefix.kv.layer0.k"][0]
    image_tokens = n_img * rep["patches_per_image"]
    noise = shapes["expert.noise"]
    d = {
        "images": n_img,
        "patches": rep["patches_per_image"],
        "vit_width": rep["vision_hidden"],
        "vit_depth": rep["vision_layers"],
        "vit_heads": rep["vision_heads"],
        "vit_mlp": vision["intermediate"],
        "width": rep["width"],
        "layers": rep["layers"],
        "heads": rep["heads"],
        "kv_heads": rep["kv_heads"],
        "head_dim": rep["head_dim"],
        "intermediate": rep["intermediate"],
        "vocab": rep["vocab"],
        "expert_width": rep["expert_width"],
        "expert_intermediate": rep["expert_intermediate"],
        "chunk": rep["chunk"],
        "model_action_dim": noise[-1],
        "action_dim": rep["action_dim"],
        "steps": rep["steps"],
        "seq": seq,
        "text": seq - image_tokens,
    }
    if noise[-2] != d["chunk"] or shapes["prefix.kv.layer0.k"][1] != d["head_dim"] * d["kv_heads"]:
        raise EcovlaError(f"expert noise {noise} / prefix K {shapes['prefix.kv.layer0.k']}")
    if expert_cfg and (
        expert_cfg.get("hidden", d["expert_width"]) != d["expert_width"]
        or expert_cfg.get("heads", d["heads"]) != d["heads"]
        or expert_cfg.get("head_dim", d["head_dim"]) != d["head_dim"]
    ):
        raise EcovlaError("the expert's config and ecovla's report disagree")
    return d


# ---------------------------------------------------------------------------------------
# PyTorch models


def cache_keyword(layer) -> str:
    """The cache keyword of this transformers version's attention (`cache` from 5.x)."""
    import inspect

    params = inspect.signature(layer.self_attn.forward).parameters
    for name in ("cache", "past_key_values", "past_key_value"):
        if name in params:
            return name
    raise UsageError("this transformers version's attention takes no K/V cache argument")


class KvCapture:
    """A duck-typed transformers cache: keeps each layer's post-RoPE K/V, returns them."""

    def __init__(self):
        self.layers = {}

    def update(self, k, v, layer_idx, *args, **kwargs):
        self.layers[layer_idx] = (k, v)
        return k, v


def run_layer(layer, x, **kwargs):
    out = layer(x, **kwargs)
    return out[0] if isinstance(out, tuple) else out


def init_random(torch, module, seed: int) -> None:
    """Unit-gain random weights (`docs/architectures.md#reference-fixtures`): the values only
    matter for keeping activations finite, not for speed."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if p.dim() >= 2:
                fan_in = p[0].numel()
                p.copy_(torch.randn(p.shape, generator=g) / math.sqrt(fan_in))
            elif "bias" in name:
                p.copy_(0.02 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=g))


class OftReference:
    """OpenVLA-OFT: timm DINOv2 + SigLIP (truncated at block depth − 2), projector, proprio,
    transformers Llama layers (bidirectional), the MLPResNet L1 head."""

    def __init__(self, torch, d: dict, seed: int = 0):
        import timm.models.vision_transformer as tvit
        from torch import nn
        from transformers import LlamaConfig, LlamaModel

        self.torch, self.d = torch, d
        w, depth = d["vit_width"], d["vit_depth"]
        common = dict(
            img_size=IMAGE,
            patch_size=PATCH,
            embed_dim=w,
            depth=depth,
            num_heads=d["vit_heads"],
            mlp_ratio=d["vit_mlp"] / w,
            num_classes=0,
        )
        self.dino = tvit.VisionTransformer(
            **common, init_values=1e-5, reg_tokens=4, no_embed_class=True, class_token=True
        )
        self.siglip = tvit.VisionTransformer(**common, class_token=False, global_pool="map")
        for vit in (self.dino, self.siglip):
            # Prismatic's readout is block depth − 2; ecovla never runs the last block.
            vit.blocks = vit.blocks[: depth - 1]
            assert vit.blocks[0].mlp.fc1.out_features == d["vit_mlp"]
        fused, h = 2 * w, d["hidden"]
        self.projector = nn.Sequential(
            nn.Linear(fused, 4 * fused), nn.GELU(), nn.Linear(4 * fused, h), nn.GELU(),
            nn.Linear(h, h),
        )
        self.proprio = nn.Sequential(nn.Linear(d["proprio_dim"], h), nn.GELU(), nn.Linear(h, h))
        cfg = LlamaConfig(
            hidden_size=h,
            intermediate_size=d["intermediate"],
            num_hidden_layers=d["layers"],
            num_attention_heads=d["heads"],
            num_key_value_heads=d["kv_heads"],
            head_dim=d["head_dim"],
            rms_norm_eps=1e-6,
            rope_theta=10000.0,
            vocab_size=d["vocab"],
            max_position_embeddings=2048,
            attn_implementation="sdpa",
        )
        self.llm = LlamaModel(cfg)
        for layer in self.llm.layers:
            layer.self_attn.is_causal = False  # OFT's fork: bidirectional SDPA
        self.head = MlpResNet(nn, d["action_dim"] * h, d["head_hidden"], d["action_dim"],
                              d["head_blocks"])
        self.modules = [self.dino, self.siglip, self.projector, self.proprio, self.llm, self.head]
        for i, m in enumerate(self.modules):
            init_random(torch, m, seed + i)
            m.eval()
        with torch.no_grad():
            self.llm.embed_tokens.weight.normal_()
        g = torch.Generator().manual_seed(seed + 100)
        self.ids = torch.randint(3, d["vocab"], (d["prompt_ids"],), generator=g)
        self.ids[0] = 1  # BOS
        self.q01 = -torch.rand(d["action_dim"], generator=g)
        self.q99 = 1 + torch.rand(d["action_dim"], generator=g)
        self.mean = torch.tensor([0.484375, 0.455078125, 0.40625]).view(3, 1, 1)
        self.std = torch.tensor([0.228515625, 0.2236328125, 0.224609375]).view(3, 1, 1)

    def inputs(self, seed: int):
        g = self.torch.Generator().manual_seed(seed)
        imgs = [
            self.torch.randint(0, 256, (IMAGE, IMAGE, 3), dtype=self.torch.uint8, generator=g)
            for _ in range(self.d["images"])
        ]
        state = self.torch.rand(self.d["proprio_dim"], generator=g)
        return imgs, state

    def vision(self, imgs, state):
        torch = self.torch
        feats = []
        for img in imgs:
            x = img.permute(2, 0, 1).float().div(255.0)
            dino_px = ((x - self.mean) / self.std).unsqueeze(0)
            sig_px = ((x - 0.5) / 0.5).unsqueeze(0)
            dino = self.dino.get_intermediate_layers(dino_px, n=1)[0]  # prefix stripped
            sig = self.siglip.get_intermediate_layers(sig_px, n=1)[0]
            feats.append(torch.cat([dino, sig], dim=-1))
        features = torch.cat(feats, dim=1)
        projected = self.projector(features)
        p = (2 * state - 1).clamp(-1, 1)
        proprio = self.proprio(p).view(1, 1, -1)
        return projected, proprio

    def llm_pass(self, projected, proprio):
        torch, d = self.torch, self.d
        emb = self.llm.embed_tokens
        text = emb(self.ids).unsqueeze(0)
        actions = torch.zeros(1, d["chunk"] * d["action_dim"], d["hidden"])
        stop = emb(torch.tensor([[2]]))
        x = torch.cat([text[:, :1], projected, proprio, text[:, 1:], actions, stop], dim=1)
        assert x.shape[1] == d["seq"], (x.shape, d["seq"])
        pos = torch.arange(x.shape[1]).unsqueeze(0)
        pe = self.llm.rotary_emb(x, pos)
        for layer in self.llm.layers:
            x = run_layer(layer, x, attention_mask=None, position_ids=pos,
                          position_embeddings=pe, is_causal=False)
        return self.llm.norm(x)

    def expert(self, hidden):
        d = self.d
        # H[NUM_PATCHES + P : … + A·K]: NUM_PATCHES counts the proprio token, P = BOS + prompt.
        start = d["images"] * d["patches"] + 1 + (d["prompt_ids"] - 1)
        h = hidden[0, start : start + d["chunk"] * d["action_dim"]]
        a = self.head(h.reshape(d["chunk"], d["action_dim"] * d["hidden"]))
        return 0.5 * (a + 1) * (self.q99 - self.q01 + 1e-8) + self.q01

    def step(self, inputs) -> dict[str, float]:
        t0 = time.perf_counter()
        projected, proprio = self.vision(*inputs)
        t1 = time.perf_counter()
        hidden = self.llm_pass(projected, proprio)
        t2 = time.perf_counter()
        self.expert(hidden)
        t3 = time.perf_counter()
        return stage_ms(t0, t1, t2, t3)


class MlpResNet:
    """OFT's `MLPResNet` (`prismatic/models/action_heads.py`), as a plain torch module."""

    def __new__(cls, nn, input_dim, hidden, output_dim, blocks):
        class Block(nn.Module):
            def __init__(self):
                super().__init__()
                self.ffn = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden),
                                         nn.ReLU())

            def forward(self, x):
                return x + self.ffn(x)

        class Net(nn.Module):
            def __init__(self):
                super().__init__()
                self.layer_norm1 = nn.LayerNorm(input_dim)
                self.fc1 = nn.Linear(input_dim, hidden)
                self.relu = nn.ReLU()
                self.mlp_resnet_blocks = nn.ModuleList([Block() for _ in range(blocks)])
                self.layer_norm2 = nn.LayerNorm(hidden)
                self.fc2 = nn.Linear(hidden, output_dim)

            def forward(self, x):
                x = self.relu(self.fc1(self.layer_norm1(x)))
                for b in self.mlp_resnet_blocks:
                    x = b(x)
                return self.fc2(self.layer_norm2(x))

        return Net()


class Pi05Reference:
    """π0.5: transformers SigLIP + projector, Gemma prefix layers keeping K/V, and the
    adaRMS flow-matching expert in plain torch."""

    def __init__(self, torch, d: dict, seed: int = 0):
        from torch import nn
        from transformers import GemmaConfig, GemmaModel, SiglipVisionConfig, SiglipVisionModel
        from transformers.models.gemma.modeling_gemma import GemmaMLP, apply_rotary_pos_emb

        self.torch, self.d, self.nn = torch, d, nn
        self.apply_rope = apply_rotary_pos_emb
        vcfg = SiglipVisionConfig(
            hidden_size=d["vit_width"],
            intermediate_size=d["vit_mlp"],
            num_hidden_layers=d["vit_depth"],
            num_attention_heads=d["vit_heads"],
            image_size=IMAGE,
            patch_size=PATCH,
            hidden_act="gelu_pytorch_tanh",
            layer_norm_eps=1e-6,
            vision_use_head=False,
            attn_implementation="sdpa",
        )
        self.siglip = SiglipVisionModel(vcfg)
        self.projector = nn.Linear(d["vit_width"], d["width"])

        def gemma_cfg(width, mlp):
            return GemmaConfig(
                hidden_size=width,
                intermediate_size=mlp,
                num_hidden_layers=d["layers"],
                num_attention_heads=d["heads"],
                num_key_value_heads=d["kv_heads"],
                head_dim=d["head_dim"],
                hidden_activation="gelu_pytorch_tanh",
                rms_norm_eps=1e-6,
                rope_theta=10000.0,
                vocab_size=d["vocab"],
                max_position_embeddings=8192,
                attn_implementation="sdpa",
            )

        self.prefix = GemmaModel(gemma_cfg(d["width"], d["intermediate"]))
        for layer in self.prefix.layers:
            layer.self_attn.is_causal = False
        self.cache_kw = cache_keyword(self.prefix.layers[0])
        ecfg = gemma_cfg(d["expert_width"], d["expert_intermediate"])
        self.expert_mod = Pi05Expert(nn, ecfg, d, GemmaMLP)
        self.rotary = self.prefix.rotary_emb  # same head_dim and θ for both towers
        self.modules = [self.siglip, self.projector, self.prefix, self.expert_mod]
        for i, m in enumerate(self.modules):
            init_random(torch, m, seed + i)
            m.eval()
        with torch.no_grad():
            self.prefix.embed_tokens.weight.normal_(std=1 / math.sqrt(d["width"]))
        g = torch.Generator().manual_seed(seed + 100)
        self.ids = torch.randint(5, d["vocab"], (d["text"],), generator=g)
        self.ids[0] = 2  # BOS
        self.q01 = -torch.rand(d["action_dim"], generator=g)
        self.q99 = 1 + torch.rand(d["action_dim"], generator=g)
        # The modulations depend on t only: computed once per step time (ecovla: at load).
        self.times = [float(torch.tensor(1.0 + k * (-1.0 / d["steps"]), dtype=torch.float32))
                      for k in range(d["steps"])]
        with torch.inference_mode():
            self.mods = [self.expert_mod.modulations(torch, t) for t in self.times]
        self.dt = float(torch.tensor(-1.0 / d["steps"], dtype=torch.float32))

    def inputs(self, seed: int):
        g = self.torch.Generator().manual_seed(seed)
        imgs = [
            self.torch.randint(0, 256, (IMAGE, IMAGE, 3), dtype=self.torch.uint8, generator=g)
            for _ in range(self.d["images"])
        ]
        return (imgs,)

    def vision(self, imgs):
        torch = self.torch
        tokens = []
        for img in imgs:  # LeRobot's embed_prefix: one camera at a time
            px = img.permute(2, 0, 1).float().div(127.5).sub(1.0).unsqueeze(0)
            tokens.append(self.siglip(pixel_values=px).last_hidden_state)
        return self.projector(torch.cat(tokens, dim=1))

    def prefix_pass(self, image_tokens):
        torch, d = self.torch, self.d
        text = self.prefix.embed_tokens(self.ids).unsqueeze(0)
        if not hasattr(self.prefix.embed_tokens, "embed_scale"):  # transformers < 5.4
            text = text * math.sqrt(d["width"])
        x = torch.cat([image_tokens, text], dim=1)
        assert x.shape[1] == d["seq"], (x.shape, d["seq"])
        pos = torch.arange(x.shape[1]).unsqueeze(0)
        pe = self.rotary(x, pos)
        cache = KvCapture()
        for layer in self.prefix.layers:
            x = run_layer(layer, x, attention_mask=None, position_ids=pos,
                          position_embeddings=pe, is_causal=False, **{self.cache_kw: cache})
        return [cache.layers[i] for i in range(d["layers"])]

    def expert(self, kv):
        torch, d = self.torch, self.d
        x = torch.randn(1, d["chunk"], d["model_action_dim"])
        pos = (d["seq"] + torch.arange(d["chunk"])).unsqueeze(0)
        pe = self.rotary(x, pos)
        for k in range(d["steps"]):
            v = self.expert_mod(torch, x, kv, pe, self.mods[k], self.apply_rope)
            x = x + self.dt * v
        a = x[0, :, : d["action_dim"]]
        return 0.5 * (a + 1) * (self.q99 - self.q01 + 1e-6) + self.q01

    def step(self, inputs) -> dict[str, float]:
        t0 = time.perf_counter()
        image_tokens = self.vision(*inputs)
        t1 = time.perf_counter()
        kv = self.prefix_pass(image_tokens)
        t2 = time.perf_counter()
        self.expert(kv)
        t3 = time.perf_counter()
        return stage_ms(t0, t1, t2, t3)


def Pi05Expert(nn, cfg, d, GemmaMLP):
    """The π0.5 action expert (LeRobot `modeling_pi05.py`, openpi `gemma_pytorch.py` with
    adaRMS Gemma layers): a plain torch module."""
    import torch
    import torch.nn.functional as F

    w, h, hkv, hd = d["expert_width"], d["heads"], d["kv_heads"], d["head_dim"]
    GQA_IN_SDPA = "enable_gqa" in (F.scaled_dot_product_attention.__doc__ or "")
    eps = 1e-6

    class AdaRms(nn.Module):
        def __init__(self):
            super().__init__()
            self.dense = nn.Linear(w, 3 * w)

        def forward(self, x, mod):
            scale, shift, gate = mod
            var = x.pow(2).mean(-1, keepdim=True)
            return x * torch.rsqrt(var + eps) * (1 + scale) + shift, gate

    class Layer(nn.Module):
        def __init__(self):
            super().__init__()
            self.input_layernorm = AdaRms()
            self.post_attention_layernorm = AdaRms()
            self.q_proj = nn.Linear(w, h * hd, bias=False)
            self.k_proj = nn.Linear(w, hkv * hd, bias=False)
            self.v_proj = nn.Linear(w, hkv * hd, bias=False)
            self.o_proj = nn.Linear(h * hd, w, bias=False)
            self.mlp = GemmaMLP(cfg)

    class Expert(nn.Module):
        def __init__(self):
            super().__init__()
            self.action_in_proj = nn.Linear(d["model_action_dim"], w)
            self.action_out_proj = nn.Linear(w, d["model_action_dim"])
            self.time_mlp_in = nn.Linear(w, w)
            self.time_mlp_out = nn.Linear(w, w)
            self.layers = nn.ModuleList([Layer() for _ in range(d["layers"])])
            self.norm = AdaRms()

        def modulations(self, torch, t):
            """Per norm `(scale, shift, gate)` of step time t (sin half first)."""
            half = w // 2
            frac = torch.linspace(0.0, 1.0, half, dtype=torch.float64)
            period = 4e-3 * (4.0 / 4e-3) ** frac
            ang = 2 * math.pi * t / period
            te = torch.cat([torch.sin(ang), torch.cos(ang)]).float().unsqueeze(0)
            cond = F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(te))))

            def split(norm):
                return tuple(norm.dense(cond).view(1, 1, 3 * w).chunk(3, dim=-1))

            per_layer = [(split(l.input_layernorm), split(l.post_attention_layernorm))
                         for l in self.layers]
            return per_layer, split(self.norm)

        def forward(self, torch, x_t, kv, pe, mods, apply_rope):
            per_layer, last = mods
            x = self.action_in_proj(x_t)
            b, s, _ = x.shape
            cos, sin = pe
            for layer, (pk, pv), (m_in, m_post) in zip(self.layers, kv, per_layer):
                y, gate = layer.input_layernorm(x, m_in)
                q = layer.q_proj(y).view(b, s, h, hd).transpose(1, 2)
                k = layer.k_proj(y).view(b, s, hkv, hd).transpose(1, 2)
                v = layer.v_proj(y).view(b, s, hkv, hd).transpose(1, 2)
                q, k = apply_rope(q, k, cos, sin)
                keys = torch.cat([pk, k], dim=2)
                values = torch.cat([pv, v], dim=2)
                # GQA as transformers' sdpa_attention_forward runs it without a mask:
                # `enable_gqa` (torch ≥ 2.5), else `repeat_kv`.
                if hkv != h and not GQA_IN_SDPA:
                    keys = keys.repeat_interleave(h // hkv, dim=1)
                    values = values.repeat_interleave(h // hkv, dim=1)
                extra = {"enable_gqa": True} if hkv != h and GQA_IN_SDPA else {}
                att = F.scaled_dot_product_attention(q, keys, values, is_causal=False, **extra)
                att = layer.o_proj(att.transpose(1, 2).reshape(b, s, h * hd))
                x = x + att * gate
                y, gate = layer.post_attention_layernorm(x, m_post)
                x = x + layer.mlp(y) * gate
            y, _ = self.norm(x, last)
            return self.action_out_proj(y)

    return Expert()


def stage_ms(t0, t1, t2, t3) -> dict[str, float]:
    return {
        "vision": (t1 - t0) * 1e3,
        "llm": (t2 - t1) * 1e3,
        "expert": (t3 - t2) * 1e3,
        "total": (t3 - t0) * 1e3,
    }


def check_bidirectional(torch, model) -> None:
    """The LLM pass must be bidirectional: the first position sees the last token."""
    with torch.inference_mode():
        if isinstance(model, OftReference):
            projected, proprio = model.vision(*model.inputs(0))
            a = model.llm_pass(projected, proprio)[0, 0]
            saved = model.ids.clone()
            model.ids[-1] = (model.ids[-1] + 1) % model.d["vocab"]
            b = model.llm_pass(projected, proprio)[0, 0]
            model.ids.copy_(saved)
        else:
            tokens = model.vision(*model.inputs(0))
            a = model.prefix_pass(tokens)[-1][0][0, 0, 0]
            saved = model.ids.clone()
            model.ids[-1] = (model.ids[-1] + 1) % model.d["vocab"]
            b = model.prefix_pass(tokens)[-1][0][0, 0, 0]
            model.ids.copy_(saved)
    if torch.allclose(a, b):
        raise UsageError("the reference's attention is causal (this transformers version "
                         "ignores is_causal=False)")


def torch_round(torch, model, steps: int, warmup: int, seed: int) -> dict:
    rows = []
    with torch.inference_mode():
        for i in range(steps + warmup):
            r = model.step(model.inputs(seed * 1000 + i))
            if i >= warmup:
                rows.append(r)
    return {"times": {st: statistics.median(r[st] for r in rows) for st in STAGES}}


# ---------------------------------------------------------------------------------------
# Main


def fmt_table(name: str, res: dict) -> str:
    lines = [
        f"{name} ({res['config']}): {res['rounds']} rounds × {res['steps']} steps, medians",
        f"{'stage':<8} {'ecovla ms':>10} {'torch ms':>10} {'ecovla/torch':>13} "
        f"{'rounds min–max':>15}",
    ]
    for st in STAGES:
        e, t = res["ecovla_ms"][st], res["torch_ms"][st]
        rr = res["ratio_rounds"][st]
        lines.append(
            f"{st:<8} {e:>10.1f} {t:>10.1f} {res['ratio'][st]:>13.3f} "
            f"{min(rr):>7.3f}–{max(rr):.3f}"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "configs",
        nargs="*",
        default=list(CONFIGS),
        help=f"config names ({', '.join(CONFIGS)}) or TOML paths; default: both",
    )
    ap.add_argument(
        "--ecovla",
        default=os.environ.get("ECOVLA_BIN", str(REPO / "target/release/ecovla")),
        help="the ecovla binary (default: $ECOVLA_BIN, else target/release/ecovla)",
    )
    ap.add_argument("--threads", type=int, default=2, help="threads for both (default 2)")
    ap.add_argument("--rounds", type=int, default=15, help="rounds per config (default 15)")
    ap.add_argument("--steps", type=int, default=3, help="measured steps per round (default 3)")
    ap.add_argument("--warmup", type=int, default=1,
                    help="steps dropped at the start of each round (default 1)")
    ap.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    ap.add_argument(
        "--omp-wait-policy",
        choices=("passive", "active", "inherit"),
        default="passive",
        help="OMP_WAIT_POLICY for torch's OpenMP workers (default passive; inherit: leave "
        "the environment's). See the docstring",
    )
    ap.add_argument(
        "--isa",
        choices=("auto", "avx2"),
        default="auto",
        help="auto: each side runs the best its libraries pick on this CPU; avx2: both are "
        "capped at AVX2 + FMA (ecovla `[model] isa = \"avx2\"`; torch via "
        + ", ".join(f"{k}={v}" for k, v in TORCH_AVX2_ENV.items())
        + "), to measure the AVX2 paths on an AVX-512 machine",
    )
    args = ap.parse_args(argv)
    if args.threads < 1 or args.rounds < 1 or args.steps < 1 or args.warmup < 0:
        ap.error("--threads, --rounds and --steps must be ≥ 1, --warmup ≥ 0")

    try:
        configs = [resolve_config(c) for c in args.configs]
        version = check_binary(args.ecovla)
        if args.omp_wait_policy != "inherit":  # read when torch loads libgomp
            os.environ["OMP_WAIT_POLICY"] = args.omp_wait_policy.upper()
        if args.isa == "avx2":  # read when torch loads
            os.environ.update(TORCH_AVX2_ENV)
        torch, transformers, timm = import_torch()
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    torch.set_num_threads(args.threads)
    cpu = cpu_model_line()
    head = {
        "cpu": cpu,
        "threads": args.threads,
        "ecovla": version,
        "ecovla_binary": args.ecovla,
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "timm": timm.__version__,
        "torch_threads": torch.get_num_threads(),
        "isa": args.isa,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "unset (libgomp: active)"),
        "rounds": args.rounds,
        "steps": args.steps,
        "warmup": args.warmup,
    }
    print(f"cpu: {cpu}; {args.threads} threads (torch.get_num_threads() = "
          f"{torch.get_num_threads()})")
    print(f"{version}; torch {torch.__version__}, transformers {transformers.__version__}, "
          f"timm {timm.__version__}")
    print(f"isa: {args.isa} (torch CPU capability {torch.backends.cpu.get_cpu_capability()})")
    results = {}
    try:
        for name, path, cfg in configs:
            with tempfile.TemporaryDirectory(prefix="ecovla-torch-ref-") as tmp:
                work = Path(tmp)
                dense = work / f"{name}-dense.toml"
                dense.write_text(dense_config(cfg, args.threads, args.isa))
                shapes = probe_layout(args.ecovla, dense, work)
                first = ecovla_round(args.ecovla, dense, 1, 0, work)
                rec = first["record"]
                if rec["threads"] != args.threads:
                    raise EcovlaError(f"ecovla ran {rec['threads']} threads, not {args.threads}")
                rep = dims_dict(rec)
                adapter = cfg["model"]["adapter"]
                if adapter == "openvla-oft":
                    d = oft_dims(cfg, rep, shapes)
                    model = OftReference(torch, d)
                else:
                    d = pi05_dims(cfg, rep, shapes)
                    model = Pi05Reference(torch, d)
                check_bidirectional(torch, model)
                print(f"\n{name}: {json.dumps(d)}", flush=True)
                rounds = []
                for r in range(args.rounds):
                    order = ("ecovla", "torch") if r % 2 == 0 else ("torch", "ecovla")
                    row = {}
                    for who in order:
                        if who == "ecovla":
                            row["ecovla"] = ecovla_round(
                                args.ecovla, dense, args.steps, args.warmup, work
                            )["times"]
                        else:
                            row["torch"] = torch_round(
                                torch, model, args.steps, args.warmup, r
                            )["times"]
                    rounds.append(row)
                    print(
                        f"  round {r + 1}: total ecovla {row['ecovla']['total']:.1f} ms, "
                        f"torch {row['torch']['total']:.1f} ms",
                        flush=True,
                    )
                res = {
                    "config": str(path.resolve().relative_to(REPO)
                                  if path.resolve().is_relative_to(REPO) else path),
                    "adapter": adapter,
                    "dims": d,
                    "rounds": args.rounds,
                    "steps": args.steps,
                    "ecovla_ms": {
                        st: statistics.median(x["ecovla"][st] for x in rounds) for st in STAGES
                    },
                    "torch_ms": {
                        st: statistics.median(x["torch"][st] for x in rounds) for st in STAGES
                    },
                    "per_round": rounds,
                }
                # Each round's ratio compares the two measured minutes apart, not tens of
                # minutes: on a drifting shared machine its median is the steadier figure.
                res["ratio_rounds"] = {
                    st: [x["ecovla"][st] / x["torch"][st] for x in rounds] for st in STAGES
                }
                res["ratio"] = {st: statistics.median(res["ratio_rounds"][st]) for st in STAGES}
                results[name] = res
    except EcovlaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1

    print()
    print(f"cpu: {cpu}; {args.threads} threads; torch {torch.__version__} eager fp32, "
          f"OMP_WAIT_POLICY {head['omp_wait_policy']}")
    for name, res in results.items():
        print()
        print(fmt_table(name, res))
        print("  total ratio per round: "
              + ", ".join(f"{x:.3f}" for x in res["ratio_rounds"]["total"]))
    if args.json:
        Path(args.json).write_text(json.dumps({**head, "results": results}, indent=2) + "\n")
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
