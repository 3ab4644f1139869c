"""Which Mamba implementation mixes the denoiser's tokens: pure-PyTorch ``mambapy`` or CUDA ``mamba_ssm``.

Both build the same mixer (in_proj -> causal depthwise conv1d -> selective scan -> gated out_proj) with the
same parameter names and shapes, so a checkpoint trained with one loads into the other. With
E = expand * d_model, R = ceil(d_model / 16) and N = d_state:

    in_proj.weight (2E, d_model)    conv1d.weight (E, 1, d_conv)    conv1d.bias (E,)
    x_proj.weight (R + 2N, E)       dt_proj.weight (E, R)           dt_proj.bias (E,)
    A_log (E, N)                    D (E,)                          out_proj.weight (d_model, E)

Verified, not assumed, against ``mambapy`` 1.2.0 ``MambaBlock`` and the published ``mamba-ssm`` 2.3.2.post1
sdist from PyPI (``mamba_ssm/modules/mamba_simple.py``, class ``Mamba``, exported as ``mamba_ssm.Mamba``):
on CPU, with the CUDA extension module stubbed out, both constructors gave identical state-dict keys and
shapes for (d_model, d_state, d_conv, expand) = (32, 16, 4, 2), (256, 16, 4, 2) and (48, 64, 3, 3); and
``Mamba`` on its slow path with mamba-ssm's own pure-PyTorch reference scan (``selective_scan_ref``),
loaded strictly with a ``MambaBlock``'s state dict, matched its outputs to 1e-8 on (3, 14, d_model) inputs.
Both use the same default initialisation (dt bias as inverse softplus of log-uniform [1e-3, 0.1], S4D-real
A_log, D = 1). Not verified here (no CUDA build available): the fused CUDA fast path itself.
"""

from __future__ import annotations

import logging

import torch
from mambapy.mamba import MambaBlock, MambaConfig
from torch import nn

MAMBA_BACKENDS = ("auto", "mambapy", "mamba_ssm")

_MAMBA_SSM_MISSING = (
    "mamba_backend='mamba_ssm' needs the `mamba-ssm` package with its CUDA kernels, which is not importable "
    "here. Install it on a CUDA machine (`pip install mamba-ssm --no-build-isolation`), or use "
    "`--policy.mamba_backend=auto` (mamba-ssm when available on CUDA, else mambapy) or `=mambapy`."
)


def _mamba_ssm_class() -> type[nn.Module]:
    try:
        from mamba_ssm import Mamba
    except ImportError as error:
        raise ImportError(f"{_MAMBA_SSM_MISSING} ({error})") from error
    return Mamba


def select_mamba_backend(prefer: str = "auto", device: str | torch.device = "cpu") -> str:
    """Resolve ``prefer`` to "mambapy" or "mamba_ssm" for a model that will run on ``device``.

    "auto" takes mamba-ssm's kernels only where they can run (a CUDA device, the package importable) and
    falls back to mambapy otherwise; an explicit "mamba_ssm" fails loudly instead of falling back.
    """
    if prefer not in MAMBA_BACKENDS:
        raise ValueError(f"`mamba_backend` must be one of {MAMBA_BACKENDS}, got {prefer!r}.")
    on_cuda = torch.device(device).type == "cuda"
    if prefer == "mambapy" or (prefer == "auto" and not on_cuda):
        return "mambapy"
    try:
        _mamba_ssm_class()
    except ImportError as error:
        if prefer == "mamba_ssm":
            raise
        logging.warning("mamba-ssm is not importable (%s); the Mamba denoiser uses mambapy on %s.", error, device)
        return "mambapy"
    if not on_cuda:
        raise ValueError(
            f"mamba_backend='mamba_ssm' runs only on CUDA, but the policy device is {device!r}; "
            "use `--policy.mamba_backend=auto` or `=mambapy` (checkpoints load into either backend)."
        )
    return "mamba_ssm"


def make_mamba_mixer(backend: str, d_model: int, d_state: int, d_conv: int, expand: int) -> nn.Module:
    """One Mamba mixer (B, T, d_model) -> (B, T, d_model) of the resolved ``backend``, with no norm or residual."""
    if backend == "mamba_ssm":
        return _mamba_ssm_class()(d_model=d_model, d_state=d_state, d_conv=d_conv, expand=expand)
    if backend == "mambapy":
        # n_layers is only read by mambapy's full model, not by a single block.
        config = MambaConfig(d_model=d_model, n_layers=1, d_state=d_state, d_conv=d_conv, expand_factor=expand)
        return MambaBlock(config)
    raise ValueError(f"Unknown Mamba backend {backend!r}; resolve it with `select_mamba_backend` first.")
