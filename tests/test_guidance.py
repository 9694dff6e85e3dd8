"""SkelSDS on the offline stand-in: finite gradients, the CFG formula, skeleton and prompt sensitivity."""
import numpy as np
import pytest
import torch

from dwg.train.guidance.loading import GuidanceLoadError, load_guidance_models
from dwg.train.guidance.sds import SkelSDS
from dwg.train.guidance.standin import build_standin

RES = 64


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    sd, cn = build_standin(tmp_path_factory.mktemp("standin"), seed=0)
    return load_guidance_models(str(sd), str(cn), device="cpu")


def _image(seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, RES, RES, generator=g).requires_grad_(True)


def _skeleton(with_limbs=True):
    img = np.zeros((RES, RES, 3), np.uint8)
    if with_limbs:
        img[10:54, 30:34] = (255, 0, 0)
        img[20:24, 12:52] = (0, 255, 85)
        img[40:60, 20:24] = (0, 0, 255)
    return img


def test_loader_names_the_field_on_a_missing_folder(tmp_path):
    with pytest.raises(GuidanceLoadError, match="guidance.sd_model"):
        load_guidance_models(str(tmp_path / "nope"), str(tmp_path / "nope2"), local_files_only=True)


def test_sds_gradient_is_finite_and_nonzero(models):
    sds = SkelSDS(models, resolution=RES)
    img = _image()
    out = sds(img, _skeleton(), "front view of a knight", generator=torch.Generator().manual_seed(1))
    out["loss"].backward()
    g = img.grad
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    assert out["grad_norm"] > 0 and np.isfinite(out["grad_norm"])
    assert 20 <= int(out["t"]) <= 980
    # t ~ U{20..980}: 0.02..0.98 of the scheduler's 1000 training steps, both ends included.
    assert models.scheduler.config.num_train_timesteps == 1000 and (sds.t_min, sds.t_max) == (20, 980)


def test_sds_follows_the_cfg_formula(models):
    """The image gradient equals J_vae^T (w (e_neg + 50 (e_text - e_neg) - noise)) / B, with the noise
    predictions made here by separate (unbatched) ControlNet + UNet calls."""
    sds = SkelSDS(models, resolution=RES, guidance_scale=50.0)
    img = _image(3)
    t = torch.tensor([500])
    noise = torch.randn(1, 4, RES // 8, RES // 8, generator=torch.Generator().manual_seed(5))
    skel = _skeleton()
    prompt = "left side view of a robot"
    out = sds(img, skel, prompt, generator=torch.Generator().manual_seed(7), t=t, noise=noise)
    out["loss"].backward()

    img2 = img.detach().clone().requires_grad_(True)
    dist = models.vae.encode(img2 * 2 - 1).latent_dist
    z = dist.sample(torch.Generator().manual_seed(7)) * 0.18215
    a = models.scheduler.alphas_cumprod[500]
    zt = (a.sqrt() * z + (1 - a).sqrt() * noise).detach()
    cond = torch.from_numpy(skel).float().permute(2, 0, 1)[None] / 255
    ids = lambda p: models.tokenizer([p], padding="max_length", max_length=77, truncation=True,
                                  return_tensors="pt").input_ids

    def eps(p):
        with torch.no_grad():
            emb = models.text_encoder(ids(p))[0]
            down, mid = models.controlnet(zt, t, encoder_hidden_states=emb, controlnet_cond=cond,
                                          conditioning_scale=1.0, return_dict=False)
            return models.unet(zt, t, encoder_hidden_states=emb, down_block_additional_residuals=down,
                               mid_block_additional_residual=mid).sample

    e_text, e_neg = eps(prompt), eps(sds.negative_prompt)
    g = e_neg + 50.0 * (e_text - e_neg) - noise
    torch.testing.assert_close(out["grad"], g, atol=1e-4, rtol=1e-4)
    (want,) = torch.autograd.grad(z, img2, g)
    torch.testing.assert_close(img.grad, want, atol=1e-5, rtol=1e-4)
    # The guidance term dominates: with scale 1 the gradient is a different vector.
    assert (e_text - e_neg).abs().max() > 1e-4


def test_skeleton_image_changes_the_gradient(models):
    sds = SkelSDS(models, resolution=RES)
    grads = []
    for skel in (_skeleton(True), _skeleton(False)):
        out = sds(_image(), skel, "front view of a dancer", generator=torch.Generator().manual_seed(2))
        grads.append(out["grad"])
    rel = (grads[0] - grads[1]).norm() / grads[0].norm()
    assert rel > 1e-2


def test_text_embeddings_are_cached_per_prompt_and_view(models):
    sds = SkelSDS(models, resolution=RES)
    calls = []
    enc = models.text_encoder
    orig = enc.forward
    enc.forward = lambda *a, **k: (calls.append(1), orig(*a, **k))[1]
    try:
        front = sds.text_embedding("front view of a cat")
        again = sds.text_embedding("front view of a cat")
        back = sds.text_embedding("back view of a cat")
    finally:
        del enc.forward
    assert len(calls) == 2 and again is front
    assert (front - back).abs().max() > 1e-4  # the byte tokenizer keeps prompts apart
