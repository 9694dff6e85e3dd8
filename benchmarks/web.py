"""The web player (`dwg-export --web`) in headless Chromium with software WebGL2 (SwiftShader).

    .venv/bin/python benchmarks/web.py [--size 512] [--frames 10] [--seconds 4]

1. Renderer choice: what Spark's splat skinning limit (4 influences) would change: the sample's
   top-8 free weights cut to 4 and renormalised, posed over the sample motion (dwg.runtime), as
   posed-position displacement and render PSNR; and the share of mesh-bound Gaussians.
2. For the sample and a 100k-Gaussian avatar (the sample's free Gaussians tiled, as
   benchmarks/play.py builds it), each as exported (SH degree 0) and as "sh3+nrd" (SH degree 3 with
   random higher-order coefficients and a 4 x 64 leaky-ReLU NRDeform graph, tests/test_web.py's
   mlp_deform_graph, run by onnxruntime-web's WASM backend with the toggle on): the folder's size,
   the page's per-frame cost per stage at --size (skin, SH colour, NRDeform, sort: in the worker;
   draw: upload + draw on the page's thread, waiting for the GPU), the whole request-to-drawn
   frame, page fps while playing (at most the motion's 30 fps: an unchanged frame is not
   redrawn), and for the degree-0 avatars the same with ?worker=0 (everything on the page's
   thread); beside them dwg.runtime's pose + render of one frame at the same size (this CPU).
Also writes benchmarks/figures/web_page.png (a screenshot of the page playing the sample).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
sys.path.insert(0, os.path.join(ROOT, "tests"))


def influences(avatar, motion):
    from dwg.runtime.avatar import Avatar
    p = motion.params(0, motion.num_frames, avatar.num_expression)
    full = avatar.pose(p)
    free = avatar.asset.free
    idx = np.argsort(-free.joint_weights, 1)[:, :4]
    kept = np.take_along_axis(free.joint_weights, idx, 1)
    four_free = dataclasses.replace(free, joint_indices=np.take_along_axis(free.joint_indices, idx, 1),
                                    joint_weights=kept / kept.sum(1, keepdims=True))
    four = Avatar(dataclasses.replace(avatar.asset, free=four_free), avatar.path).pose(p)
    N = avatar.asset.num_free
    d = np.linalg.norm(full.means[:, :N] - four.means[:, :N], axis=-1) * 1000
    cam = avatar.front_camera(512)
    psnrs = []
    for k in range(0, motion.num_frames, 10):
        a, b = avatar.render(full, k, cam).astype(float), avatar.render(four, k, cam).astype(float)
        psnrs.append(10 * np.log10(255 ** 2 / max(np.mean((a - b) ** 2), 1e-12)))
    print("Spark's 4-influence limit on the sample (top-8 -> top-4, renormalised), sample motion:")
    print(f"  weight mass beyond the top 4: mean {(1 - kept.sum(1)).mean():.4f}, max {(1 - kept.sum(1)).max():.4f}")
    print(f"  free Gaussian displacement: mean {d.mean():.3f} mm, p99 {np.percentile(d, 99):.3f} mm, max {d.max():.2f} mm")
    print(f"  render PSNR top-4 vs top-8 (512 px, front, every 10th frame): min {min(psnrs):.1f} dB, "
          f"mean {np.mean(psnrs):.1f} dB")
    print(f"  mesh-bound Gaussians (on skinned triangles, not bones): {avatar.asset.num_bound} of "
          f"{avatar.num_gaussians} ({100 * avatar.asset.num_bound / avatar.num_gaussians:.0f}%)")


def folder_mb(folder):
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(folder) for f in fs) / 1e6


def page(driver, url, size, frames, seconds, nrdeform=False, screenshot=None):
    from test_web import open_page
    from dwg.runtime.cameras import intrinsics, look_at
    open_page(driver, url)
    driver.set_script_timeout(300)
    meta = driver.execute_script("return dwg.meta")
    lo, hi = np.array(meta["bounds"][0]), np.array(meta["bounds"][1])
    c = 0.5 * (lo + hi)
    dist = 0.6 * (hi[1] - lo[1]) / np.tan(np.radians(15)) + 0.5
    driver.execute_script("return dwg.setCamera(...arguments)", look_at(c + [0, 0, dist], c).ravel().tolist(),
                          intrinsics(30, size, size).ravel().tolist(), size, size)
    if nrdeform:
        driver.execute_script("return dwg.setNRDeform(true)")
    driver.execute_script("return dwg.bench(2)")  # warm-up: shader compile, JIT
    stages = driver.execute_script("return dwg.bench(arguments[0])", frames)
    driver.execute_script("dwg.play()")
    time.sleep(seconds)
    fps = driver.execute_script("return dwg.stats.fps")
    if screenshot:
        driver.execute_script("location.reload()")
        open_page(driver, url)
        time.sleep(2)
        driver.save_screenshot(screenshot)
    return stages, fps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=4.0)
    a = ap.parse_args()
    from play import scaled_asset
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from test_web import CHROMEDRIVER, CHROMIUM, chromium_options

    from dwg.export.web import export_web, make_server
    from dwg.runtime.avatar import Avatar
    from dwg.runtime.motion import load_motion, resample
    from dwg.runtime.play import sample_paths
    from dwg.usd import read_avatar, write_avatar

    avatar_path, motion_path = sample_paths()
    sample = Avatar.load(avatar_path)
    motion = resample(load_motion(motion_path), 30.0)
    influences(sample, motion)
    if not (CHROMIUM and CHROMEDRIVER):
        sys.exit("benchmarks/web.py: Chromium is not installed (apt-get install chromium chromium-driver)")
    from test_web import mlp_deform_graph, sh3_asset

    def reference_ms(path):
        av = Avatar.load(path)
        cam = av.front_camera(a.size)
        av.render(av.pose(motion.params(0, 1, av.num_expression)), 0, cam)  # JIT warm-up
        t0 = time.perf_counter()
        for k in range(3):
            av.render(av.pose(motion.params(k, k + 1, av.num_expression)), 0, cam)
        return av.num_gaussians, (time.perf_counter() - t0) / 3 * 1000

    with tempfile.TemporaryDirectory() as tmp:
        avatars = {"sample": avatar_path}
        big = scaled_asset(read_avatar(avatar_path), 100_000)
        write_avatar(big, os.path.join(tmp, "100k.usdz"))
        avatars["100k"] = os.path.join(tmp, "100k.usdz")
        for name in ("sample", "100k"):
            rich = sh3_asset(asset=read_avatar(avatars[name]))
            # Offsets of a trained graph's size (mm), so the draw costs what the undeformed one does.
            rich.graphs = dict(rich.graphs, nrdeform=mlp_deform_graph(position_scale=0.002, scale_scale=1e-5))
            avatars[name + " sh3+nrd"] = os.path.join(tmp, f"{name}_rich.usdz")
            write_avatar(rich, avatars[name + " sh3+nrd"])
        driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=chromium_options())
        print(f"\npage in headless Chromium (SwiftShader WebGL2, this CPU), {a.size}x{a.size}, ms/frame (mean of "
              f"{a.frames}); skin/SH/NRDeform/sort in the worker unless 'page thread' | dwg.runtime pose + render, same size")
        try:
            for name in ("sample", "sample sh3+nrd", "100k", "100k sh3+nrd"):
                rich = "sh3+nrd" in name
                folder = export_web(os.path.join(tmp, "web_" + name.replace(" ", "_")), avatars[name], [motion_path],
                                    nrdeform=rich)
                server = make_server(folder, port=0)
                threading.Thread(target=server.serve_forever, daemon=True).start()
                url = f"http://127.0.0.1:{server.server_address[1]}/index.html"
                G, ref = reference_ms(avatars[name])
                modes = [("worker", "")] + ([] if rich else [("page thread", "?worker=0")])
                for mode, query in modes:
                    shot = (os.path.join(ROOT, "benchmarks", "figures", "web_page.png")
                            if name == "sample" and not query else None)
                    st, fps = page(driver, url + query, a.size, a.frames, a.seconds, rich, shot)
                    print(f"  {name:<15} {mode:<11} {G:>7} G, folder {folder_mb(folder):5.1f} MB | skin {st['skin_ms']:6.1f}"
                          f"  SH {st['sh_ms']:5.1f}  NRDeform {st['deform_ms']:6.1f}  sort {st['sort_ms']:5.1f}"
                          f"  draw {st['draw_ms']:6.1f}  frame {st['frame_ms']:6.1f} | page {fps:5.2f} fps"
                          f" | dwg.runtime {ref:6.1f} ms/frame", flush=True)
                server.shutdown()
        finally:
            driver.quit()


if __name__ == "__main__":
    main()
