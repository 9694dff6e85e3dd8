"""Load the SD 1.5 + ControlNet components with diffusers/transformers from hub ids or local folders.

``sd_model`` is a Stable Diffusion 1.5 layout (hub id such as
``stable-diffusion-v1-5/stable-diffusion-v1-5`` or a local folder with the subfolders unet/, vae/,
text_encoder/, tokenizer/, scheduler/); ``controlnet_model`` is a ControlNetModel folder or hub id
(``lllyasviel/control_v11p_sd15_openpose``). The offline stand-in (standin.py) writes the same layout
and is loaded by this same code.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch

from dwg.usd.errors import DwgError


class GuidanceLoadError(DwgError):
    """A guidance model could not be loaded (the message names the config field and the fix)."""


@dataclass
class GuidanceModels:
    tokenizer: object
    text_encoder: torch.nn.Module
    unet: torch.nn.Module
    controlnet: torch.nn.Module
    vae: torch.nn.Module
    scheduler: object
    dtype: torch.dtype
    device: torch.device


def default_dtype(device: torch.device | str) -> torch.dtype:
    """fp16 on CUDA (as the authors run SD 1.5), fp32 elsewhere."""
    return torch.float16 if torch.device(device).type == "cuda" else torch.float32


def load_guidance_models(sd_model: str, controlnet_model: str, device="cpu", dtype: torch.dtype | None = None,
                         local_files_only: bool = False) -> GuidanceModels:
    """from_pretrained every component; all networks frozen (requires_grad False) and in eval mode."""
    device = torch.device(device)
    dtype = dtype or default_dtype(device)
    with _quiet():
        return _load(sd_model, controlnet_model, device, dtype, local_files_only)


@contextlib.contextmanager
def _quiet():
    """Silence the libraries' per-shard progress bars and low-memory hints while loading."""
    from diffusers.utils import logging as dlog
    from transformers.utils import logging as tlog

    prev_d, prev_t = dlog.get_verbosity(), tlog.get_verbosity()
    dlog.set_verbosity_error()
    tlog.set_verbosity_error()
    tlog.disable_progress_bar()
    try:
        yield
    finally:
        dlog.set_verbosity(prev_d)
        tlog.set_verbosity(prev_t)
        tlog.enable_progress_bar()


def _load(sd_model, controlnet_model, device, dtype, local_files_only) -> GuidanceModels:
    from diffusers import AutoencoderKL, ControlNetModel, DDPMScheduler, UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    kw = {"local_files_only": local_files_only}

    def load(what, field, fn):
        try:
            return fn()
        except (OSError, ValueError, EnvironmentError) as exc:
            raise GuidanceLoadError(
                f"guidance.{field}: could not load the {what} from {sd_model if field == 'sd_model' else controlnet_model!r} "
                f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); point it at a local "
                f"diffusers folder or a reachable hub id, or use --preset smoke for the offline stand-in") from exc

    tokenizer = load("tokenizer", "sd_model", lambda: CLIPTokenizer.from_pretrained(sd_model, subfolder="tokenizer", **kw))
    text_encoder = load("text encoder", "sd_model", lambda: CLIPTextModel.from_pretrained(
        sd_model, subfolder="text_encoder", torch_dtype=dtype, **kw))
    unet = load("UNet", "sd_model", lambda: UNet2DConditionModel.from_pretrained(
        sd_model, subfolder="unet", torch_dtype=dtype, **kw))
    vae = load("VAE", "sd_model", lambda: AutoencoderKL.from_pretrained(sd_model, subfolder="vae", torch_dtype=dtype, **kw))
    scheduler = load("scheduler", "sd_model", lambda: DDPMScheduler.from_pretrained(sd_model, subfolder="scheduler", **kw))
    controlnet = load("ControlNet", "controlnet_model", lambda: ControlNetModel.from_pretrained(
        controlnet_model, torch_dtype=dtype, **kw))
    for m in (text_encoder, unet, vae, controlnet):
        m.to(device)
        m.eval()
        m.requires_grad_(False)
    return GuidanceModels(tokenizer, text_encoder, unet, controlnet, vae, scheduler, dtype, device)
