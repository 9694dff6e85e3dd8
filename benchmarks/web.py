"""The web player (`dwg-export --web`) in headless Chromium with software WebGL2 (SwiftShader).

    .venv/bin/python benchmarks/web.py [--size 512] [--frames 10] [--seconds 4]

1. Renderer choice: what Spark's splat skinning limit (4 influences) would change: the sample's
   top-8 free weights cut to 4 and renormalised, posed over the sample motion (dwg.runtime), as
   posed-position displacement and render PSNR; and the share of mesh-bound Gaussians.
2. For the sample and a 100k-Gaussian avatar (the sample's free Gaussians tiled, as
   benchmarks/play.py builds it): the folder's size, the page's per-frame JS cost per stage
   (skin, sort, draw; draw waits for the GPU) at --size, page fps while playing, and beside them
   dwg.runtime's pose + render of one frame at the same size (the reference path, this CPU).
Also writes benchmarks/figures/web_page.png (a screenshot of the page playing the sample).
"""
from __future__ import annotations

import argparse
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
    W = avatar.feeds["free_weights"]
    idx = np.argsort(-W, 1)[:, :4]
    kept = np.take_along_axis(W, idx, 1)
    W4 = np.zeros_like(W)
    np.put_along_axis(W4, idx, kept / kept.sum(1, keepdims=True), 1)
    cut = Avatar(avatar.asset, avatar.path)
    cut.feeds = dict(avatar.feeds, free_weights=W4)
    four = cut.pose(p)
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


def page(driver, url, size, frames, seconds, screenshot=None):
    from test_web import open_page
    from dwg.runtime.cameras import intrinsics, look_at
    open_page(driver, url)
    meta = driver.execute_script("return dwg.meta")
    lo, hi = np.array(meta["bounds"][0]), np.array(meta["bounds"][1])
    c = 0.5 * (lo + hi)
    dist = 0.6 * (hi[1] - lo[1]) / np.tan(np.radians(15)) + 0.5
    driver.execute_script("dwg.setCamera(...arguments)", look_at(c + [0, 0, dist], c).ravel().tolist(),
                          intrinsics(30, size, size).ravel().tolist(), size, size)
    driver.execute_script("dwg.bench(2)")  # warm-up: shader compile, JIT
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
    with tempfile.TemporaryDirectory() as tmp:
        big = os.path.join(tmp, "avatar_100k.usdz")
        write_avatar(scaled_asset(read_avatar(avatar_path), 100_000), big)
        driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=chromium_options())
        print(f"\npage in headless Chromium (SwiftShader WebGL2, this CPU), {a.size}x{a.size}, ms/frame "
              f"(mean of {a.frames}) | dwg.runtime pose + render of one frame, same size")
        try:
            for name, path in (("sample", avatar_path), ("100k", big)):
                folder = export_web(os.path.join(tmp, f"web_{name}"), path, [motion_path])
                server = make_server(folder, port=0)
                threading.Thread(target=server.serve_forever, daemon=True).start()
                shot = os.path.join(ROOT, "benchmarks", "figures", "web_page.png") if name == "sample" else None
                stages, fps = page(driver, f"http://127.0.0.1:{server.server_address[1]}/index.html",
                                   a.size, a.frames, a.seconds, shot)
                server.shutdown()
                av = Avatar.load(path)
                cam = av.front_camera(a.size)
                av.render(av.pose(motion.params(0, 1, av.num_expression)), 0, cam)  # JIT warm-up
                t0 = time.perf_counter()
                for k in range(3):
                    av.render(av.pose(motion.params(k, k + 1, av.num_expression)), 0, cam)
                ref = (time.perf_counter() - t0) / 3 * 1000
                print(f"  {name:<7} {av.num_gaussians:>7} Gaussians, folder {folder_mb(folder):5.1f} MB | "
                      f"skin {stages['skin_ms']:6.1f}  sort {stages['sort_ms']:6.1f}  draw {stages['draw_ms']:7.1f} | "
                      f"page {fps:5.2f} fps | dwg.runtime {ref:6.1f} ms/frame ({1000 / ref:5.2f} fps)")
        finally:
            driver.quit()


if __name__ == "__main__":
    main()
