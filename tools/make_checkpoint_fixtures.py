#!/usr/bin/env python3
"""Writes the small checkpoint fixtures that ecovla-core's loader tests read.

Every file is written by the real libraries (``torch.save`` and ``safetensors.torch``), so
the Rust readers are tested against the exact bytes those libraries produce, and CI needs
no Python.

Rerun (from the repository root; needs python3 with torch 2.x and safetensors)::

    python3 tools/make_checkpoint_fixtures.py

It rewrites ``ecovla-core/tests/fixtures/checkpoint/`` completely. The output is
deterministic (fixed seed, fixed key order, safetensors metadata limited to
``{"format": "pt"}``), so rerunning it with the same library versions gives the same
bytes and an empty ``git diff``.

Files written:

- ``nested_state.pt``: ``torch.save`` of a plain dict ``{"model": {"action_model": ...,
  "llm_backbone": ...}, "step": 10}`` (the CogACT layout), whose inner ``OrderedDict``
  carries ``module.``-prefixed keys with f32, bf16, f16 and int64 tensors, a 0-dim
  tensor, a row view with a storage offset, a transposed (non-contiguous) view, and
  tensors that share one storage.
- ``action_head--10_checkpoint.pt``, ``proprio_projector--10_checkpoint.pt``: OpenVLA-OFT
  style DDP state dicts (``module.`` prefix, ``_metadata`` attribute set through BUILD),
  the action head in bf16, the proprio projector in f32, tiny widths.
- ``sharded/``: ``model-0000{1,2}-of-00002.safetensors`` + ``model.safetensors.index.json``
  (bf16 and f32 tensors, Llama-style names).
- ``single/model.safetensors``: one file whose keys carry a ``model.`` prefix.
- ``expected.json``: for every fixture, each tensor's name (as stored), dtype, shape and
  all of its values (converted to float; int64 values are exact integers).
"""

import collections
import json
import os
import shutil

import torch
from safetensors.torch import save_file

ROOT = os.path.join(
    os.path.dirname(os.path.abspath(__file__)),
    "..",
    "ecovla-core",
    "tests",
    "fixtures",
    "checkpoint",
)

DTYPE_NAMES = {
    torch.float32: "F32",
    torch.bfloat16: "BF16",
    torch.float16: "F16",
    torch.int64: "I64",
}


def describe(tensors):
    """name -> {dtype, shape, values} for expected.json."""
    out = {}
    for name, t in tensors.items():
        if t.dtype == torch.int64:
            values = [int(v) for v in t.flatten().tolist()]
        else:
            values = [float(v) for v in t.float().flatten().tolist()]
        out[name] = {
            "dtype": DTYPE_NAMES[t.dtype],
            "shape": list(t.shape),
            "values": values,
        }
    return out


def flatten(tree, prefix=""):
    """Nested dicts -> {"a.b.c": tensor}, skipping non-tensor leaves."""
    flat = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, name + "."))
        elif isinstance(value, torch.Tensor):
            flat[name] = value
    return flat


def rounded(shape, dtype=torch.float32, scale=1.0):
    """Random values on a coarse grid, exactly representable in bf16 and f16."""
    return (torch.randint(-64, 64, shape).float() * (scale / 16.0)).to(dtype)


def nested_state():
    base = rounded((4, 6))
    action_model = collections.OrderedDict()
    action_model["module.net.x_embedder.weight"] = rounded((3, 4))
    action_model["module.net.x_embedder.bias"] = rounded((3,))
    action_model["module.net.norm.weight"] = rounded((5,), torch.bfloat16)
    action_model["module.net.proj.weight"] = rounded((2, 3), torch.float16)
    action_model["module.net.steps"] = torch.tensor([7, -2, 1 << 40], dtype=torch.int64)
    action_model["module.net.scale"] = torch.tensor(1.5)
    llm = collections.OrderedDict()
    llm["module.base"] = base
    llm["module.rows"] = base[1:3]  # storage offset 6, shares base's storage
    llm["module.base_again"] = base  # the same tensor twice
    llm["module.transposed"] = base.t()  # strides (1, 6)
    return {"model": {"action_model": action_model, "llm_backbone": llm}, "step": 10}


class MLPResNetBlock(torch.nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.ffn = torch.nn.Sequential(torch.nn.LayerNorm(dim), torch.nn.Linear(dim, dim))


class ActionHeadModel(torch.nn.Module):
    """The parameter layout of OFT's MLPResNet (tiny widths; chunk 2, action dim 3)."""

    def __init__(self, hidden=8, action_dim=3, chunk=2):
        super().__init__()
        self.layer_norm1 = torch.nn.LayerNorm(hidden * action_dim)
        self.fc1 = torch.nn.Linear(hidden * action_dim, hidden)
        self.mlp_resnet_blocks = torch.nn.ModuleList([MLPResNetBlock(hidden) for _ in range(2)])
        self.layer_norm2 = torch.nn.LayerNorm(hidden)
        self.fc2 = torch.nn.Linear(hidden, action_dim)


class ActionHead(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.model = ActionHeadModel()


class ProprioProjector(torch.nn.Module):
    def __init__(self, proprio_dim=4, hidden=8):
        super().__init__()
        self.fc1 = torch.nn.Linear(proprio_dim, hidden)
        self.fc2 = torch.nn.Linear(hidden, hidden)


class DataParallelLike(torch.nn.Module):
    """Holds the wrapped module as `.module`, as DDP does, so keys get `module.`."""

    def __init__(self, inner):
        super().__init__()
        self.module = inner


def randomize(module, dtype):
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(rounded(tuple(p.shape)))
    return module.to(dtype)


def llama_shards():
    hidden, inter = 8, 12
    first = {
        "language_model.model.embed_tokens.weight": rounded((10, hidden), torch.bfloat16),
        "language_model.model.layers.0.mlp.gate_proj.weight": rounded(
            (inter, hidden), torch.bfloat16
        ),
        "language_model.model.layers.0.input_layernorm.weight": rounded((hidden,)),
    }
    second = {
        "language_model.model.layers.0.mlp.down_proj.weight": rounded(
            (hidden, inter), torch.bfloat16
        ),
        "language_model.model.norm.weight": rounded((hidden,)),
    }
    return first, second


def main():
    torch.manual_seed(0)
    if os.path.isdir(ROOT):
        shutil.rmtree(ROOT)
    os.makedirs(os.path.join(ROOT, "sharded"))
    os.makedirs(os.path.join(ROOT, "single"))
    expected = {}

    tree = nested_state()
    torch.save(tree, os.path.join(ROOT, "nested_state.pt"))
    expected["nested_state.pt"] = describe(flatten(tree))

    head = DataParallelLike(randomize(ActionHead(), torch.bfloat16))
    head_sd = head.state_dict()
    torch.save(head_sd, os.path.join(ROOT, "action_head--10_checkpoint.pt"))
    expected["action_head--10_checkpoint.pt"] = describe(head_sd)

    proprio = DataParallelLike(randomize(ProprioProjector(), torch.float32))
    proprio_sd = proprio.state_dict()
    torch.save(proprio_sd, os.path.join(ROOT, "proprio_projector--10_checkpoint.pt"))
    expected["proprio_projector--10_checkpoint.pt"] = describe(proprio_sd)

    first, second = llama_shards()
    shard_names = ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"]
    weight_map = {}
    for shard, tensors in zip(shard_names, (first, second)):
        save_file(tensors, os.path.join(ROOT, "sharded", shard), metadata={"format": "pt"})
        weight_map.update({name: shard for name in tensors})
    total = sum(t.numel() * t.element_size() for t in {**first, **second}.values())
    index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
    with open(os.path.join(ROOT, "sharded", "model.safetensors.index.json"), "w") as f:
        json.dump(index, f, indent=2)
        f.write("\n")
    expected["sharded"] = describe({**first, **second})

    single = {
        "model.vision.patch_embed.weight": rounded((4, 3, 2, 2)),
        "model.vision.patch_embed.bias": rounded((4,), torch.float16),
        "model.lm_head.weight": rounded((6, 4), torch.bfloat16),
    }
    save_file(single, os.path.join(ROOT, "single", "model.safetensors"), metadata={"format": "pt"})
    expected["single/model.safetensors"] = describe(single)

    # One tensor per line: small, and reviewable as a diff.
    lines = []
    for fixture in sorted(expected):
        entries = [
            f"    {json.dumps(name)}: {json.dumps(info, sort_keys=True)}"
            for name, info in sorted(expected[fixture].items())
        ]
        lines.append(f"  {json.dumps(fixture)}: {{\n" + ",\n".join(entries) + "\n  }")
    with open(os.path.join(ROOT, "expected.json"), "w") as f:
        f.write("{\n" + ",\n".join(lines) + "\n}\n")


if __name__ == "__main__":
    main()
