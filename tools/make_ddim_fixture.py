#!/usr/bin/env python3
"""Writes the DDIM reference of ``ecovla_nn::sampling`` from CogACT's own diffusion code:
``nn/tests/fixtures/sampling/ddim_cogact.safetensors``, read by ``nn/tests/sampling_fixture.rs``.

Rerun (from the repository root; python3 with torch and numpy, e.g. ``pip install torch
numpy`` in a virtual environment), with the path of a checkout of microsoft/CogACT (the
directory that holds ``action_model/``)::

    python3 tools/make_ddim_fixture.py /path/to/CogACT

Only ``action_model/__init__.py``, ``gaussian_diffusion.py``, ``respace.py`` and
``diffusion_utils.py`` are imported (not the DiT, which needs timm); their SHA-256 digests
are written into the fixture's metadata. The fixture was made from CogACT commit
b174a1b86deedfab4d198d935207e7bb0527994e.

What it runs: ``create_diffusion`` with the arguments of CogACT's ``ActionModel.create_ddim``
(``microsoft/CogACT: action_model/action_model.py``): ``timestep_respacing="ddim10"``,
``noise_schedule="squaredcos_cap_v2"``, ``diffusion_steps=100``, ``sigma_small=True``,
``learn_sigma=False``; then ``ddim_sample_loop_progressive`` with ``clip_denoised=False``
and ``eta=0.0`` as ``vla/cogactvla.py`` calls it, in float32 on the CPU, on a fixed initial
noise of shape (2, 16, 7) (two sequences of 16 actions × 7 dims), over a deterministic fake
network instead of the DiT:

    eps[b, j] = f32(tanh(0.3 * x[b, j] + 0.001 * t[b] * K[j] + z[b]))

computed in float64 (``math.tanh``) from the f32 ``x`` and rounded once to f32, with ``j``
the flat index within a sequence, ``K[j] = (j % 13) / 4 - 1.5``, ``t`` the model timestep
(after the respacing map) and ``z[b]`` the condition of sequence ``b``: ``Z_COND = 0.25``,
``Z_UNCOND = -0.5``. Two samplings:

- ``plain``: two different noise sequences, both conditioned (``z = Z_COND``);
- ``cfg``: classifier-free guidance with scale 1.5 as ``DiT.forward_with_cfg``
  (``microsoft/CogACT: action_model/models.py``) does it: the noise is the first sequence
  duplicated, the network runs the first half twice as one batch with
  ``z = [Z_COND, Z_UNCOND]``, ``eps = uncond + scale * (cond - uncond)`` is used for both
  halves.

Each runs twice, under two meanings of ``th.sqrt`` in ``ddim_sample`` (the only
non-basic f32 op on the sample's path, applied to the f32 ``alpha_bar_prev``):

- ``ieee``: a correctly rounded f32 square root (IEEE 754; CUDA's ``sqrtf`` is correctly
  rounded under nvcc's default ``-prec-sqrt=true``), computed as ``sqrt`` in float64 rounded to f32, which is exact for f32 inputs; the
  gaussian_diffusion module's ``th`` is swapped for a proxy of torch with this ``sqrt``,
  nothing else changes. This is the reference ``ecovla_nn::sampling`` matches.
- ``torch_cpu``: the upstream code unchanged on PyTorch's CPU build, whose f32 ``sqrt`` is
  not correctly rounded (torch 2.15.0 on x86-64: one ulp off for about 20% of inputs,
  here at 2 of the 10 steps). Its two f32 roots per step are written too, so the test can
  replay upstream's CPU run with them and check every other op bit for bit.

What it writes: per sampling ``v``, ``v.noise`` (2, 16, 7) F32; per meaning ``m`` and
sampling ``v``, ``m.v.timesteps`` (10,) I64 (the model timestep of each call, 90 … 0), ``m.v.x``
(10, 2, 16, 7) F32 (the sample after each step), ``m.v.sample`` (2, 16, 7) F32 (what
``ddim_sample_loop`` returns); ``torch_cpu.sqrt_alphas_cumprod_prev`` and
``torch_cpu.sqrt_one_minus_alphas_cumprod_prev`` (10,) F32 (``th.sqrt`` of the f32
``alpha_bar_prev`` and ``1 - alpha_bar_prev`` per respaced index, as ``ddim_sample`` forms
them); and the schedule in F64: ``base.alphas_cumprod`` (100,), ``schedule.betas``,
``schedule.alphas_cumprod``, ``schedule.alphas_cumprod_prev``,
``schedule.sqrt_recip_alphas_cumprod``, ``schedule.sqrt_recipm1_alphas_cumprod`` (10,) and
``schedule.timestep_map`` (10,) I64. Metadata: the constants above, the torch and numpy
versions and the digests. The file is the same byte for byte on every rerun (sorted
header, fixed seed, no timestamps).
"""

import argparse
import hashlib
import importlib
import json
import math
import os
import struct
import sys

import numpy as np
import torch

HORIZON, DIMS = 16, 7
DDIM = "ddim10"
DIFFUSION_STEPS = 100
CFG_SCALE = 1.5
Z_COND, Z_UNCOND = 0.25, -0.5
NOISE_SEED = 0
K = [(j % 13) / 4 - 1.5 for j in range(HORIZON * DIMS)]

OUT = os.path.join(
    os.path.dirname(os.path.abspath(__file__)),
    "..",
    "nn",
    "tests",
    "fixtures",
    "sampling",
    "ddim_cogact.safetensors",
)
UPSTREAM_FILES = ["__init__.py", "gaussian_diffusion.py", "respace.py", "diffusion_utils.py"]


def load_upstream(root):
    """Imports ``action_model`` (the package of the four diffusion files) from ``root``."""
    package = os.path.join(root, "action_model")
    for name in UPSTREAM_FILES:
        if not os.path.isfile(os.path.join(package, name)):
            sys.exit(f"{package}/{name} not found: pass the root of a microsoft/CogACT checkout")
    sys.path.insert(0, os.path.abspath(root))
    action_model = importlib.import_module("action_model")
    digests = {}
    for name in UPSTREAM_FILES:
        with open(os.path.join(package, name), "rb") as f:
            digests[name] = hashlib.sha256(f.read()).hexdigest()
    return action_model, digests


def fake_network(x, t, z):
    """The fake ε-network of the module docstring over a batch ``x`` (B, 16, 7)."""
    assert x.dtype == torch.float32 and x.shape[1:] == (HORIZON, DIMS)
    out = torch.empty_like(x)
    for b in range(x.shape[0]):
        tb = int(t[b])
        row = [math.tanh(0.3 * v + 0.001 * tb * K[j] + z[b]) for j, v in enumerate(x[b].reshape(-1).tolist())]
        out[b] = torch.tensor(row, dtype=torch.float64).to(torch.float32).reshape(HORIZON, DIMS)
    return out


class IeeeSqrtTorch:
    """torch, with ``sqrt`` correctly rounded: in float64, rounded to the input's dtype (exact
    for f32 inputs, since float64 carries more than twice f32's precision plus two bits)."""

    def __getattr__(self, name):
        return getattr(torch, name)

    @staticmethod
    def sqrt(x):
        return torch.sqrt(x.double()).to(x.dtype)


class Recorder:
    """Records the model timesteps of each call (they are the same for the whole batch)."""

    def __init__(self):
        self.timesteps = []

    def seen(self, t):
        values = t.tolist()
        assert len(set(values)) == 1, values
        self.timesteps.append(values[0])


def plain_model(recorder):
    def model(x, t, z):
        recorder.seen(t)
        return fake_network(x, t, z)

    return model


def cfg_model(recorder):
    # The steps of DiT.forward_with_cfg (microsoft/CogACT: action_model/models.py) with the
    # fake network in place of DiT.forward.
    def model(x, t, z, cfg_scale):
        recorder.seen(t)
        half = x[: len(x) // 2]
        combined = torch.cat([half, half], dim=0)
        model_out = fake_network(combined, t, z)
        eps, rest = model_out[:, :, :DIMS], model_out[:, :, DIMS:]
        cond_eps, uncond_eps = torch.split(eps, len(eps) // 2, dim=0)
        half_eps = uncond_eps + cfg_scale * (cond_eps - uncond_eps)
        eps = torch.cat([half_eps, half_eps], dim=0)
        return torch.cat([eps, rest], dim=2)

    return model


def run(diffusion, model, noise, model_kwargs, recorder):
    kwargs = dict(
        noise=noise,
        clip_denoised=False,
        model_kwargs=model_kwargs,
        progress=False,
        device=noise.device,
        eta=0.0,
    )
    steps = [out["sample"].clone() for out in diffusion.ddim_sample_loop_progressive(model, noise.shape, **kwargs)]
    timesteps = list(recorder.timesteps)
    sample = diffusion.ddim_sample_loop(model, noise.shape, **kwargs)
    assert torch.equal(sample, steps[-1])
    return timesteps, torch.stack(steps), sample


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("cogact", help="root of a microsoft/CogACT checkout (holds action_model/)")
    args = parser.parse_args()
    action_model, digests = load_upstream(args.cogact)
    torch.set_num_threads(1)

    # As ActionModel.create_ddim (microsoft/CogACT: action_model/action_model.py).
    diffusion = action_model.create_diffusion(
        timestep_respacing=DDIM,
        noise_schedule="squaredcos_cap_v2",
        diffusion_steps=DIFFUSION_STEPS,
        sigma_small=True,
        learn_sigma=False,
    )
    base_betas = action_model.gaussian_diffusion.get_named_beta_schedule("squaredcos_cap_v2", DIFFUSION_STEPS)
    base_alphas_cumprod = np.cumprod(1.0 - base_betas, axis=0)

    gen = torch.Generator().manual_seed(NOISE_SEED)
    noise = torch.randn(2, HORIZON, DIMS, generator=gen, dtype=torch.float32)
    half = noise[:1]
    cfg_noise = torch.cat([half, half], 0)
    tensors = {"plain.noise": noise.numpy().copy(), "cfg.noise": cfg_noise.numpy().copy()}
    gd = action_model.gaussian_diffusion
    for meaning, th in [("ieee", IeeeSqrtTorch()), ("torch_cpu", torch)]:
        gd.th = th
        recorder = Recorder()
        kwargs = dict(z=[Z_COND, Z_COND])
        timesteps, steps, sample = run(diffusion, plain_model(recorder), noise, kwargs, recorder)
        tensors.update(variant(f"{meaning}.plain", timesteps, steps, sample))

        recorder = Recorder()
        kwargs = dict(z=[Z_COND, Z_UNCOND], cfg_scale=CFG_SCALE)
        timesteps, steps, sample = run(diffusion, cfg_model(recorder), cfg_noise, kwargs, recorder)
        assert torch.equal(sample[0], sample[1]), "both CFG halves follow one trajectory"
        tensors.update(variant(f"{meaning}.cfg", timesteps, steps, sample))
    gd.th = torch

    # ddim_sample's roots: th.sqrt of the f32 alpha_bar_prev (from _extract_into_tensor).
    prev = torch.from_numpy(diffusion.alphas_cumprod_prev).float()
    tensors["torch_cpu.sqrt_alphas_cumprod_prev"] = torch.sqrt(prev).numpy()
    tensors["torch_cpu.sqrt_one_minus_alphas_cumprod_prev"] = torch.sqrt(1 - prev).numpy()
    ieee = IeeeSqrtTorch()
    roots = [torch.sqrt(prev), torch.sqrt(1 - prev)]
    differs = [int((a != b).sum()) for a, b in zip(roots, [ieee.sqrt(prev), ieee.sqrt(1 - prev)])]
    print("steps where PyTorch's CPU sqrt is not correctly rounded (sqrt(abp), sqrt(1-abp)):", differs)

    tensors["base.alphas_cumprod"] = base_alphas_cumprod.astype(np.float64)
    for name in [
        "betas",
        "alphas_cumprod",
        "alphas_cumprod_prev",
        "sqrt_recip_alphas_cumprod",
        "sqrt_recipm1_alphas_cumprod",
    ]:
        tensors[f"schedule.{name}"] = np.ascontiguousarray(getattr(diffusion, name), dtype=np.float64)
    tensors["schedule.timestep_map"] = np.array(diffusion.timestep_map, dtype=np.int64)

    metadata = {
        "timestep_respacing": DDIM,
        "noise_schedule": "squaredcos_cap_v2",
        "diffusion_steps": str(DIFFUSION_STEPS),
        "eta": "0.0",
        "cfg_scale": repr(CFG_SCALE),
        "z_cond": repr(Z_COND),
        "z_uncond": repr(Z_UNCOND),
        "fake_network": "f32(tanh(0.3*x + 0.001*t*K[j] + z)), K[j] = (j % 13)/4 - 1.5, in float64",
        "noise": f"torch.randn(2, {HORIZON}, {DIMS}) from torch.Generator().manual_seed({NOISE_SEED})",
        "sqrt": "ieee: correctly rounded f32 sqrt; torch_cpu: PyTorch's CPU th.sqrt, unchanged",
        "torch": torch.__version__,
        "numpy": np.__version__,
    }
    metadata.update({f"sha256.action_model/{k}": v for k, v in digests.items()})
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    write_safetensors(OUT, tensors, metadata)
    print(f"wrote {os.path.normpath(OUT)} ({os.path.getsize(OUT)} bytes)")
    print("model timesteps:", timesteps)


def write_safetensors(path, tensors, metadata):
    """The safetensors layout, deterministically: the header's keys sorted, the tensors'
    little-endian data in name order."""
    dtypes = {np.dtype("float32"): "F32", np.dtype("float64"): "F64", np.dtype("int64"): "I64"}
    header = {"__metadata__": dict(sorted(metadata.items()))}
    blobs = []
    offset = 0
    for name in sorted(tensors):
        array = np.ascontiguousarray(tensors[name])
        data = array.astype(array.dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {
            "dtype": dtypes[array.dtype],
            "shape": list(array.shape),
            "data_offsets": [offset, offset + len(data)],
        }
        blobs.append(data)
        offset += len(data)
    text = json.dumps(header, separators=(",", ":"), sort_keys=True).encode()
    text += b" " * (-len(text) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for data in blobs:
            f.write(data)


def variant(name, timesteps, steps, sample):
    return {
        f"{name}.timesteps": np.array(timesteps, dtype=np.int64),
        f"{name}.x": steps.numpy().copy(),
        f"{name}.sample": sample.numpy().copy(),
    }


if __name__ == "__main__":
    main()
