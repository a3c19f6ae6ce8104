#!/usr/bin/env python3
"""Writes the malformed CogACT checkpoints of the error tests
(``adapters/cogact/tests/fixtures/bad/*.pt``), each a few KB: the release container
``torch.save({"model": {...}})`` with small tensors and ONE defect.

Rerun (from the repository root; python3 with torch)::

    python3 tools/make_cogact_bad_checkpoints.py

- ``list-entry.pt``: ``model.projector`` holds a list beside its tensors (a pickle value
  other than tensors and dicts);
- ``foreign-object.pt``: ``model.action_model`` holds an ``argparse.Namespace`` (a class
  the restricted reader must refuse without running it);
- ``missing-action-model.pt``: no ``action_model`` module;
- ``dit-shapes.pt``: the DiT's ``positional_embedding`` is narrower than ``x_embedder``;
- ``no-model-key.pt``: a bare state dict, not ``{"model": ...}``;
- ``no-vision.pt`` (not a defect): no ``vision_backbone``, as a run with a frozen vision
  backbone saves it (the towers then come from ``[model] vision_checkpoint``);
- ``with-ema.pt`` (not a defect): an ``ema_diffusion`` module beside the four, as
  ``save_full_model`` runs write it.

The error tests copy the tiny release's ``config.json`` and ``dataset_statistics.json``
next to each file.
"""

import argparse
import collections
import os

import torch

OUT = os.path.join("adapters", "cogact", "tests", "fixtures", "bad")


def t(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, generator=g)


def modules(pos_width=32):
    dit = collections.OrderedDict(
        [
            ("net.x_embedder.linear.weight", t(32, 7)),
            ("net.x_embedder.linear.bias", t(32)),
            ("net.z_embedder.linear.weight", t(32, 48)),
            ("net.positional_embedding", t(17, pos_width)),
            ("net.blocks.0.attn.qkv.weight", t(96, 32)),
            ("net.blocks.0.mlp.fc1.weight", t(128, 32)),
        ]
    )
    return collections.OrderedDict(
        [
            ("action_model", dit),
            ("vision_backbone", collections.OrderedDict([("dino_featurizer.pos_embed", t(1, 4, 8))])),
            ("projector", collections.OrderedDict([("projector.0.weight", t(8, 8))])),
            ("llm_backbone", collections.OrderedDict([("llm.model.norm.weight", t(48))])),
        ]
    )


def save(name, obj):
    path = os.path.join(OUT, name)
    torch.save(obj, path)
    print(f"{path}: {os.path.getsize(path)} bytes")


def main():
    os.makedirs(OUT, exist_ok=True)
    m = modules()
    m["projector"]["projector.extra"] = [1, 2, 3]
    save("list-entry.pt", {"model": m})
    m = modules()
    m["action_model"]["args"] = argparse.Namespace(depth=2)
    save("foreign-object.pt", {"model": m})
    m = modules()
    del m["action_model"]
    save("missing-action-model.pt", {"model": m})
    save("dit-shapes.pt", {"model": modules(pos_width=30)})
    save("no-model-key.pt", modules()["projector"])
    m = modules()
    del m["vision_backbone"]
    save("no-vision.pt", {"model": m})
    m = modules()
    m["ema_diffusion"] = collections.OrderedDict(
        (k, v.clone()) for k, v in m["action_model"].items()
    )
    save("with-ema.pt", {"model": m})


if __name__ == "__main__":
    main()
