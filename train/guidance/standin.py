"""A tiny, fully offline SD1.5-shaped guidance stack built from the same diffusers/transformers classes.

Layout written (the folders diffusers' ``from_pretrained`` reads), loadable by ``loading.load_guidance_models``:

    <root>/sd/{unet,vae,text_encoder,tokenizer,scheduler}/   (SD 1.5 folder layout)
    <root>/controlnet/                                      (ControlNetModel)

The UNet has SD 1.5's block structure at small widths (3 cross-attention down blocks + 1 plain),
the VAE downsamples by 8 like SD's, the tokenizer is a byte-level CLIP BPE with no merges (so every
prompt tokenises differently), and ControlNet's zero-initialised output convolutions are re-initialised
so the skeleton image actually changes the noise prediction.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

TINY_UNET = dict(
    sample_size=8, in_channels=4, out_channels=4, layers_per_block=1,
    block_out_channels=(8, 16, 32, 32),
    down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
    up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
    cross_attention_dim=32, attention_head_dim=2, norm_num_groups=4,
)
TINY_VAE = dict(
    in_channels=3, out_channels=3, latent_channels=4, layers_per_block=1, norm_num_groups=4,
    block_out_channels=(8, 8, 16, 16), sample_size=64, scaling_factor=0.18215,
    down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
)
TINY_CONTROLNET_EMBEDDING = (4, 8, 16, 16)  # 4 entries: 8x downsample to the latent size
TINY_TEXT = dict(hidden_size=32, intermediate_size=37, num_attention_heads=4, num_hidden_layers=2,
                 max_position_embeddings=77, projection_dim=32)


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2/CLIP's reversible byte -> printable unicode table (written out here, it is a fixed spec)."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, map(chr, cs)))


def write_byte_tokenizer(folder: Path) -> None:
    """vocab.json: 256 byte symbols, each also with '</w>', then <|startoftext|>, <|endoftext|>; empty merges."""
    folder.mkdir(parents=True, exist_ok=True)
    symbols = list(_bytes_to_unicode().values())
    vocab = {}
    for s in symbols:
        vocab[s] = len(vocab)
    for s in symbols:
        vocab[s + "</w>"] = len(vocab)
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab), encoding="utf-8")
    (folder / "merges.txt").write_text("#version: 0.2\n", encoding="utf-8")
    from transformers import CLIPTokenizer

    tok = CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), model_max_length=77)
    tok.save_pretrained(str(folder))


def build_standin(root, seed: int = 0) -> tuple[Path, Path]:
    """Build and save the tiny stack under ``root``; returns (sd_folder, controlnet_folder). Under a second."""
    from diffusers import AutoencoderKL, ControlNetModel, DDPMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    root = Path(root)
    sd, cn = root / "sd", root / "controlnet"
    write_byte_tokenizer(sd / "tokenizer")
    gen_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        text = CLIPTextModel(CLIPTextConfig(vocab_size=514, bos_token_id=512, eos_token_id=513, pad_token_id=513,
                                            **TINY_TEXT))
        unet = UNet2DConditionModel(**TINY_UNET)
        vae = AutoencoderKL(**TINY_VAE)
        controlnet = ControlNetModel.from_unet(unet, conditioning_embedding_out_channels=TINY_CONTROLNET_EMBEDDING)
        # ControlNet starts as a no-op (zero convs); give them weights so the conditioning is visible.
        # The conditioning embedding gets variance-preserving (He) weights too: with PyTorch's default
        # init the skeleton's signal fades to ~1e-4 of the latent's through its 8 small convolutions.
        emb = controlnet.controlnet_cond_embedding
        for conv in [emb.conv_in, *emb.blocks, emb.conv_out]:
            torch.nn.init.kaiming_normal_(conv.weight, nonlinearity="relu")
        for conv in list(controlnet.controlnet_down_blocks) + [controlnet.controlnet_mid_block]:
            torch.nn.init.normal_(conv.weight, std=0.3)
            torch.nn.init.normal_(conv.bias, std=0.1)
    finally:
        torch.random.set_rng_state(gen_state)
    scheduler = DDPMScheduler(num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012,
                              beta_schedule="scaled_linear", clip_sample=False,
                              steps_offset=1)
    from .loading import _quiet

    with _quiet():
        text.save_pretrained(str(sd / "text_encoder"))
        unet.save_pretrained(str(sd / "unet"))
        vae.save_pretrained(str(sd / "vae"))
        scheduler.save_pretrained(str(sd / "scheduler"))
        controlnet.save_pretrained(str(cn))
    return sd, cn


def ensure_standin(root, seed: int = 0) -> tuple[Path, Path]:
    """Build the stand-in under ``root`` once; later calls reuse it (checked by its ControlNet config)."""
    root = Path(root)
    if (root / "controlnet" / "config.json").exists() and (root / "sd" / "unet" / "config.json").exists():
        return root / "sd", root / "controlnet"
    import shutil

    tmp = root.with_name(root.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    build_standin(tmp, seed)
    if root.exists():  # an incomplete earlier build
        shutil.rmtree(root)
    tmp.replace(root)
    return root / "sd", root / "controlnet"
