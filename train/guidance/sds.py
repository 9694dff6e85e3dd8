"""Skeleton-guided score distillation (SkelSDS) with SD 1.5 + ControlNet openpose
(the paper's method, the authors' constants).

Latent SDS for renders x (B, 3, H, W) in [0, 1] and skeleton images c (B, 3, H', W') in [0, 1]:

    z = 0.18215 * VAE.encode(resize(x, R) * 2 - 1)          (with gradient)
    t ~ U{t_min .. t_max}, eps ~ N(0, I), z_t = sqrt(a_t) z + sqrt(1 - a_t) eps   (DDPM)
    e_y, e_neg = UNet(z_t; t, prompt / negative prompt, ControlNet(z_t; t, ., resize(c, R)) * scale)
    e = e_neg + s * (e_y - e_neg)                             (CFG, s = 50)
    g = w(t) (e - eps),  loss = 0.5 * ||z - stopgrad(z - g)||^2 / B   so d loss / d z = g / B.

Networks run under no_grad except the VAE encoder; fp16 on CUDA, fp32 on CPU (the models' dtype).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .loading import GuidanceModels

DEFAULT_NEGATIVE_PROMPT = (
    "lowres, bad anatomy, bad hands, text, error, missing fingers, extra digit, fewer digits, cropped, "
    "worst quality, low quality, normal quality, jpeg artifacts, signature, watermark, username, blurry, "
    "extra limbs, extra arms, extra legs, malformed limbs, fused fingers, too many fingers, long neck, "
    "mutated hands, poorly drawn hands, poorly drawn face, mutation, deformed, disfigured, ugly, "
    "duplicate, morbid, mutilated, out of frame, bad proportions, gross proportions"
)


def skeleton_to_tensor(skeleton, device=None) -> torch.Tensor:
    """uint8 (H, W, 3) / (B, H, W, 3) numpy or a float (B, 3, H, W) tensor in [0, 1] -> float (B, 3, H, W)."""
    if isinstance(skeleton, torch.Tensor) and skeleton.dtype.is_floating_point:
        return skeleton.to(device)
    arr = np.asarray(skeleton)
    if arr.ndim == 3:
        arr = arr[None]
    return torch.from_numpy(arr.astype(np.float32) / 255.0).permute(0, 3, 1, 2).contiguous().to(device)


class SkelSDS:
    """Skeleton-conditioned SDS loss. Call with renders, skeletons and (view) prompts; see module docstring."""

    def __init__(self, models: GuidanceModels, guidance_scale: float = 50.0, conditioning_scale: float = 1.0,
                 t_range: tuple[float, float] = (0.02, 0.98), resolution: int = 512, weight: float = 1.0,
                 negative_prompt: str = DEFAULT_NEGATIVE_PROMPT, vae_sample: bool = True):
        self.m = models
        self.guidance_scale = float(guidance_scale)
        self.conditioning_scale = float(conditioning_scale)
        n = models.scheduler.config.num_train_timesteps
        self.t_min, self.t_max = int(round(t_range[0] * n)), int(round(t_range[1] * n))
        self.resolution = int(resolution)
        self.weight = float(weight)
        self.negative_prompt = negative_prompt
        self.vae_sample = bool(vae_sample)
        self.scaling = float(getattr(models.vae.config, "scaling_factor", 0.18215))
        self.alphas_cumprod = models.scheduler.alphas_cumprod.to(models.device, torch.float32)
        self._text_cache: dict[str, torch.Tensor] = {}

    @torch.no_grad()
    def text_embedding(self, prompt: str) -> torch.Tensor:
        """(1, 77, D) CLIP embedding of ``prompt``, computed once per distinct string (prompt + view)."""
        emb = self._text_cache.get(prompt)
        if emb is None:
            tok = self.m.tokenizer([prompt], padding="max_length", max_length=self.m.tokenizer.model_max_length,
                                   truncation=True, return_tensors="pt")
            emb = self.m.text_encoder(tok.input_ids.to(self.m.device))[0].to(self.m.dtype)
            self._text_cache[prompt] = emb
        return emb

    def encode(self, image: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> float32 latents (B, 4, R/8, R/8), differentiable."""
        x = image
        if x.shape[-2:] != (self.resolution, self.resolution):
            x = F.interpolate(x, (self.resolution, self.resolution), mode="bilinear", align_corners=False)
        dist = self.m.vae.encode((x * 2.0 - 1.0).to(self.m.dtype)).latent_dist
        z = dist.sample(generator) if self.vae_sample else dist.mean
        return z.float() * self.scaling

    @torch.no_grad()
    def predict_noise(self, latents_noisy, t, text_emb, cond) -> torch.Tensor:
        """ControlNet-conditioned UNet noise prediction, float32 (B, 4, h, w)."""
        dt = self.m.dtype
        down, mid = self.m.controlnet(latents_noisy.to(dt), t, encoder_hidden_states=text_emb,
                                      controlnet_cond=cond.to(dt), conditioning_scale=self.conditioning_scale,
                                      return_dict=False)
        eps = self.m.unet(latents_noisy.to(dt), t, encoder_hidden_states=text_emb,
                          down_block_additional_residuals=down, mid_block_additional_residual=mid).sample
        return eps.float()

    def __call__(self, image: torch.Tensor, skeleton, prompts, generator: torch.Generator | None = None,
                 t: torch.Tensor | None = None, noise: torch.Tensor | None = None) -> dict:
        """image (B, 3, H, W) in [0, 1] with grad; skeleton (B, 3, H', W') in [0, 1] or uint8 HWC; prompts a
        string or B strings. ``generator`` (on the models' device) drives the VAE sample, t and noise.

        Returns loss (scalar, differentiable), grad_norm (float), t (B,) long, latents and grad (detached).
        """
        b = image.shape[0]
        dev = self.m.device
        prompts = [prompts] * b if isinstance(prompts, str) else list(prompts)
        cond = skeleton_to_tensor(skeleton, dev)
        if cond.shape[0] == 1 and b > 1:
            cond = cond.expand(b, -1, -1, -1)
        if cond.shape[-2:] != (self.resolution, self.resolution):
            cond = F.interpolate(cond, (self.resolution, self.resolution), mode="bilinear", align_corners=False)

        latents = self.encode(image, generator)
        if t is None:
            t = torch.randint(self.t_min, self.t_max + 1, (b,), generator=generator, device=dev)
        t = t.to(dev).long()
        if noise is None:
            noise = torch.randn(latents.shape, generator=generator, device=dev, dtype=torch.float32)
        with torch.no_grad():
            a = self.alphas_cumprod[t].view(b, 1, 1, 1)
            noisy = a.sqrt() * latents + (1.0 - a).sqrt() * noise
            text = torch.cat([self.text_embedding(p) for p in prompts]
                             + [self.text_embedding(self.negative_prompt)] * b)
            eps = self.predict_noise(torch.cat([noisy, noisy]), torch.cat([t, t]), text, torch.cat([cond, cond]))
            eps_text, eps_neg = eps.chunk(2)
            eps_cfg = eps_neg + self.guidance_scale * (eps_text - eps_neg)
            grad = self.weight * (eps_cfg - noise)
        target = (latents - grad).detach()
        loss = 0.5 * F.mse_loss(latents, target, reduction="sum") / b
        return {"loss": loss, "grad_norm": float(grad.norm()), "t": t.detach(), "latents": latents.detach(),
                "grad": grad}


def build_sds(g, device, models=None, standin_root=None) -> SkelSDS:
    """SkelSDS from a ``dwg.train.config.GuidanceConfig`` ``g``: ``models`` when given, else the models
    g names (the offline stand-in stack, built under g.standin_dir or ``standin_root``, when g.standin)."""
    from pathlib import Path

    from dwg.train.guidance.loading import load_guidance_models

    if models is None:
        sd, cn = g.sd_model, g.controlnet_model
        if g.standin:
            from dwg.train.guidance.standin import ensure_standin

            sd, cn = ensure_standin(Path(g.standin_dir) if g.standin_dir else Path(standin_root or "."))
        dtype = torch.float16 if (torch.device(device).type == "cuda" and g.fp16) else torch.float32
        models = load_guidance_models(str(sd), str(cn), device, dtype, g.local_files_only)
    return SkelSDS(models, g.guidance_scale, g.conditioning_scale, tuple(g.t_range), g.resolution, g.weight,
                   g.negative_prompt or DEFAULT_NEGATIVE_PROMPT)


def sds_background(kind: str, generator: torch.Generator, device) -> torch.Tensor:
    """(3,) colour behind an SDS render: "white", "black" or "random" (uniform, from ``generator``)."""
    if kind == "white":
        return torch.ones(3, device=device)
    if kind == "black":
        return torch.zeros(3, device=device)
    return torch.rand(3, generator=generator, device=device)
