"""CogACT's DDIM sampler (as ``CogACT.predict_action`` runs it), written for the fixture generator.

Written from microsoft/CogACT @ b174a1b8 (MIT License, Copyright (c) Microsoft
Corporation): ``action_model/__init__.py`` (``create_diffusion``),
``action_model/gaussian_diffusion.py`` (``get_named_beta_schedule``,
``betas_for_alpha_bar``, ``GaussianDiffusion.__init__``, ``p_mean_variance``,
``_predict_xstart_from_eps``, ``_predict_eps_from_xstart``, ``ddim_sample``,
``ddim_sample_loop_progressive``, ``_extract_into_tensor``) and
``action_model/respace.py`` (``space_timesteps``, ``SpacedDiffusion``, ``_WrappedModel``),
restricted to the path ``predict_action(use_ddim=True, num_ddim_steps=10)`` takes:
ε-prediction, ``clip_denoised=False``, η = 0.

Op order (architecture reference §7.27), per step ``i`` = 9 … 0 of the spaced process:

- the schedule arrays are float64 numpy; each coefficient is cast to the sample's dtype
  when it is used (``_extract_into_tensor(...).float()``);
- the model gets the ORIGINAL timestep ``timestep_map[i]`` (90, 80, …, 0) as int64;
- ``x0 = sqrt_recip_ac[i]·x − sqrt_recipm1_ac[i]·ε_net``;
- ``ε = (sqrt_recip_ac[i]·x − x0) / sqrt_recipm1_ac[i]`` (re-derived from x0);
- ``x ← x0·sqrt(ac_prev[i]) + sqrt(1 − ac_prev[i] − σ²)·ε`` with σ = 0 (η = 0). The
  ``+ nonzero_mask·σ·noise`` term of upstream adds an exact zero and is left out;
- the two square roots are taken of the f32 coefficients at run time. ``sqrt="ieee"``
  (default) takes a correctly rounded square root (float64 ``sqrt`` rounded to float32,
  exact for f32 inputs), which is what ``ecovla_nn::sampling`` and CUDA do;
  ``sqrt="torch"`` is PyTorch's CPU ``torch.sqrt``, which is not correctly rounded for
  some inputs (``tools/make_ddim_fixture.py``).
"""

import math

import numpy as np
import torch

DIFFUSION_STEPS = 100


def betas_for_alpha_bar(num_diffusion_timesteps, alpha_bar, max_beta=0.999):
    betas = []
    for i in range(num_diffusion_timesteps):
        t1 = i / num_diffusion_timesteps
        t2 = (i + 1) / num_diffusion_timesteps
        betas.append(min(1 - alpha_bar(t2) / alpha_bar(t1), max_beta))
    return np.array(betas)


def squaredcos_cap_v2(num_diffusion_timesteps=DIFFUSION_STEPS):
    return betas_for_alpha_bar(num_diffusion_timesteps, lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2)


def space_timesteps_ddim(num_timesteps, desired_count):
    """``space_timesteps(num_timesteps, f"ddim{desired_count}")``."""
    if desired_count == 1:
        return {50}
    for i in range(1, num_timesteps):
        if len(range(0, num_timesteps, i)) == desired_count:
            return set(range(0, num_timesteps, i))
    raise ValueError(f"cannot create exactly {num_timesteps} steps with an integer stride")


class Schedule:
    """The float64 arrays of ``GaussianDiffusion.__init__`` that DDIM uses."""

    def __init__(self, betas):
        betas = np.array(betas, dtype=np.float64)
        assert betas.ndim == 1 and (betas > 0).all() and (betas <= 1).all()
        self.betas = betas
        self.num_timesteps = int(betas.shape[0])
        alphas = 1.0 - betas
        self.alphas_cumprod = np.cumprod(alphas, axis=0)
        self.alphas_cumprod_prev = np.append(1.0, self.alphas_cumprod[:-1])
        self.sqrt_recip_alphas_cumprod = np.sqrt(1.0 / self.alphas_cumprod)
        self.sqrt_recipm1_alphas_cumprod = np.sqrt(1.0 / self.alphas_cumprod - 1)


class SpacedSchedule(Schedule):
    """``SpacedDiffusion``: the retained steps' betas recomputed from the base alphas_cumprod."""

    def __init__(self, use_timesteps, base_betas):
        use_timesteps = set(use_timesteps)
        base = Schedule(base_betas)
        last_alpha_cumprod = 1.0
        new_betas = []
        self.timestep_map = []
        for i, alpha_cumprod in enumerate(base.alphas_cumprod):
            if i in use_timesteps:
                new_betas.append(1 - alpha_cumprod / last_alpha_cumprod)
                last_alpha_cumprod = alpha_cumprod
                self.timestep_map.append(i)
        super().__init__(np.array(new_betas))


def create_ddim(ddim_step=10, diffusion_steps=DIFFUSION_STEPS):
    """``ActionModel.create_ddim``: ``create_diffusion("ddim10", "squaredcos_cap_v2", 100, sigma_small=True,
    learn_sigma=False)``; the variance settings do not enter DDIM with η = 0."""
    return SpacedSchedule(space_timesteps_ddim(diffusion_steps, ddim_step), squaredcos_cap_v2(diffusion_steps))


def _sqrt(x, mode):
    if mode == "ieee" and x.dtype == torch.float32:
        return torch.sqrt(x.double()).to(torch.float32)
    return torch.sqrt(x)


def _coef(arr, i, dtype):
    # _extract_into_tensor: th.from_numpy(arr)[timesteps].float() (a 0-d tensor here; upstream
    # broadcasts it by adding zeros, which is exact)
    return torch.from_numpy(arr)[i].to(dtype)


def ddim_sample_loop_progressive(model, schedule, noise, model_kwargs, eta=0.0, sqrt="ieee",
                                 rederive_eps=True):
    """Yields the sample after each step (first the one after t = 90). ``model(x, t, **kwargs)``
    is the network (``DiT.forward_with_cfg``); it receives the original timesteps.
    ``rederive_eps=False`` is the self-check's deliberate mistake (ε_net used directly)."""
    assert eta == 0.0, "only the deterministic DDIM path (eta = 0) is written out"
    x = noise
    dtype = x.dtype
    B = x.shape[0]
    map_tensor = torch.tensor(schedule.timestep_map, dtype=torch.int64)
    for i in list(range(schedule.num_timesteps))[::-1]:
        t = torch.tensor([i] * B)
        new_ts = map_tensor[t]  # _WrappedModel
        eps_net = model(x, new_ts, **model_kwargs)
        sr = _coef(schedule.sqrt_recip_alphas_cumprod, i, dtype)
        srm1 = _coef(schedule.sqrt_recipm1_alphas_cumprod, i, dtype)
        pred_xstart = sr * x - srm1 * eps_net  # _predict_xstart_from_eps (clip_denoised=False)
        if rederive_eps:
            eps = (sr * x - pred_xstart) / srm1  # _predict_eps_from_xstart
        else:
            eps = eps_net
        alpha_bar_prev = _coef(schedule.alphas_cumprod_prev, i, dtype)
        sigma = torch.zeros((), dtype=dtype)  # eta * ... with eta = 0.0
        x = pred_xstart * _sqrt(alpha_bar_prev, sqrt) + _sqrt(1 - alpha_bar_prev - sigma ** 2, sqrt) * eps
        yield x
