"""Seconds per Stage I step (pretraining and SDS) at several render sizes.

    python benchmarks/train_step.py --sizes 64 128 --models standin            # CPU-sized
    python benchmarks/train_step.py --sizes 64 128 256 512 --models standin sd15 --preset paper   # GPU box

"standin" is the tiny offline stack; "sd15" builds UNet, ControlNet, VAE and CLIP text encoder at SD 1.5's
real sizes with random weights (the real cost, no download; guidance at 512), keeping only the stand-in's
tokenizer and scheduler.
"""
import argparse
import tempfile
import time

import torch

SD15_UNET = dict(sample_size=64, in_channels=4, out_channels=4, layers_per_block=2,
                 block_out_channels=(320, 640, 1280, 1280),
                 down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
                 up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
                 cross_attention_dim=768, attention_head_dim=8, norm_num_groups=32)
SD15_VAE = dict(in_channels=3, out_channels=3, latent_channels=4, layers_per_block=2, norm_num_groups=32,
                block_out_channels=(128, 256, 512, 512), sample_size=512, scaling_factor=0.18215,
                down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4)


def sd15_models(device, dtype, root):
    from diffusers import AutoencoderKL, ControlNetModel, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    from dwg.train.guidance.loading import load_guidance_models
    from dwg.train.guidance.standin import build_standin

    sd, cn = build_standin(root)
    m = load_guidance_models(str(sd), str(cn), device, dtype)
    m.unet = UNet2DConditionModel(**SD15_UNET).to(device, dtype).eval().requires_grad_(False)
    m.controlnet = ControlNetModel.from_unet(m.unet).to(device, dtype).eval().requires_grad_(False)
    m.vae = AutoencoderKL(**SD15_VAE).to(device, dtype).eval().requires_grad_(False)
    m.text_encoder = CLIPTextModel(CLIPTextConfig(vocab_size=514, hidden_size=768, intermediate_size=3072,
                                                  num_attention_heads=12, num_hidden_layers=12,
                                                  max_position_embeddings=77)).to(device, dtype).eval()
    return m


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--models", nargs="+", default=["standin"], choices=["standin", "sd15"])
    ap.add_argument("--preset", default="smoke")
    ap.add_argument("--steps", type=int, default=6, help="steps per phase (the first is dropped)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from dwg.train.config import build_stage1_config
    from dwg.train.guidance.loading import load_guidance_models
    from dwg.train.guidance.standin import build_standin
    from dwg.train.stage1 import Stage1Trainer, resolve_device

    dev = resolve_device("auto")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind in args.models:
            dtype = torch.float16 if dev.type == "cuda" else torch.float32
            if kind == "standin":
                sd, cn = build_standin(f"{tmp}/si")
                models = load_guidance_models(str(sd), str(cn), dev, dtype)
            else:
                models = sd15_models(dev, dtype, f"{tmp}/sd15")
            for size in args.sizes:
                gres = 512 if kind == "sd15" else 64
                cfg = build_stage1_config(args.preset, overrides={
                    "prompt": "a knight", "pretrain.steps": args.steps, "sds_steps": args.steps,
                    "pretrain.resolution": size, "resolution_schedule": [[0, size]], "guidance.resolution": gres,
                    "snapshot_every": 0, "checkpoint_every": 0, "march.warmup_steps": 0})
                tr = Stage1Trainer(cfg, f"{tmp}/run{size}{kind}", guidance_models=models, progress=False)
                times = {"pretrain": [], "sds": []}
                for _ in range(2 * args.steps):
                    ph = "pretrain" if tr.step < cfg.pretrain.steps else "sds"
                    if dev.type == "cuda":
                        torch.cuda.synchronize()
                    t0 = time.perf_counter()
                    tr.train_step()
                    if dev.type == "cuda":
                        torch.cuda.synchronize()
                    times[ph].append(time.perf_counter() - t0)
                # Drop the first step of each phase (occupancy update, lazy model set-up); report the median
                # and the best (the best is what a shared machine's contention distorts least).
                stat = {k: (sorted(v[1:] or v)[len(v[1:] or v) // 2], min(v[1:] or v)) for k, v in times.items()}
                rows.append((kind, size, *stat["pretrain"], *stat["sds"]))
    print(f"device: {dev} ({torch.cuda.get_device_name() if dev.type == 'cuda' else f'{args.threads} CPU threads'}), "
          f"preset {args.preset}")
    print(f"{'guidance':>8} {'size':>5} {'pretrain s/step (median, best)':>31} {'sds s/step (median, best)':>26}")
    for kind, size, p, pb, s, sb in rows:
        print(f"{kind:>8} {size:>5} {p:>20.3f} {pb:>10.3f} {s:>15.3f} {sb:>10.3f}")


if __name__ == "__main__":
    main()
