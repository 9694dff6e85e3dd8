"""The web player (`dwg-export --web`) in a real headless Chromium against dwg.runtime's render."""
import base64
import json
import os
import shutil
import threading
import time

import numpy as np
import pytest

from dwg.export.web import export_web, make_server
from dwg.runtime.cameras import spherical_camera
from dwg.runtime.motion import load_motion, resample
from dwg.runtime.play import sample_paths

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
FRAME = 37
SIZE = 256


def chromium_options():
    """Headless Chromium with software WebGL2 (SwiftShader through ANGLE) and the console log kept."""
    from selenium import webdriver
    o = webdriver.ChromeOptions()
    o.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
              "--enable-unsafe-swiftshader", "--window-size=800,700", "--force-device-scale-factor=1"):
        o.add_argument(a)
    o.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return o


# Only where Chromium cannot be installed: .ci/run installs Debian's chromium and chromium-driver.
needs_browser = pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER), reason="Chromium and chromedriver are not "
                                   "installed (Debian: apt-get install chromium chromium-driver)")


@pytest.fixture(scope="module")
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=chromium_options())
    yield driver
    driver.quit()


def serve(folder):
    server = make_server(folder, port=0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}/index.html"


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    avatar, motion = sample_paths()
    folder = export_web(tmp_path_factory.mktemp("web") / "site", avatar, [motion])
    server, url = serve(folder)
    yield folder, url
    server.shutdown()


def sh3_asset(seed=0, asset=None):
    """An avatar (the sample's by default) with SH degree 3: its colours plus random higher-order coefficients."""
    from dwg.usd import read_avatar
    asset = asset or read_avatar(sample_paths()[0])
    rng = np.random.default_rng(seed)
    for g in (asset.free, asset.bound):
        g.sh = np.concatenate([g.sh[:, :1], rng.normal(0, 0.5, (len(g), 15, 3))], 1).astype(np.float32)
    asset.sh_degree = 3
    return asset


def open_page(driver, url):
    driver.set_script_timeout(60)
    driver.get(url)
    got = driver.execute_async_script("const done = arguments[0]; if (!window.dwg) done('player.js did not run');"
                                      " else window.dwg.ready.then(() => done(true), (e) => done(String(e)));")
    assert got is True, f"the page did not load: {got}; console: {driver.get_log('browser')}"


def capture(driver, frame, camera, background=(1.0, 1.0, 1.0)) -> np.ndarray:
    driver.execute_script("const [k, v, K, w, h, bg] = arguments; dwg.setBackground(bg); dwg.setFrame(k);"
                          " return dwg.setCamera(v, K, w, h);", frame, camera.viewmat.ravel().tolist(),
                          camera.K.ravel().tolist(), camera.width, camera.height, list(background))
    return capture_current(driver)


def capture_current(driver) -> np.ndarray:
    """The canvas as (H, W, 3) uint8 RGB, rendered now with the page's current state."""
    import cv2
    png = base64.b64decode(driver.execute_script("return dwg.capture()").split(",", 1)[1])
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def psnr(a, b) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)))


def test_folder_is_self_contained(served):
    folder, _ = served
    manifest = json.load(open(os.path.join(folder, "avatar.json")))
    assert sorted(os.listdir(folder)) == ["avatar.bin", "avatar.json", "index.html", "motions", "player.js", "skin.js",
                                          "worker.js"]
    html = "".join(open(os.path.join(folder, f)).read() for f in ("index.html", "player.js", "skin.js", "worker.js"))
    assert "http://" not in html and "https://" not in html  # nothing fetched from elsewhere
    motion = resample(load_motion(sample_paths()[1]), manifest["fps"])
    assert manifest["motions"][0]["frames"] == motion.num_frames
    end = max(a["offset"] + int(np.prod(a["shape"])) * np.dtype(a["dtype"]).itemsize for a in manifest["arrays"].values())
    assert end == os.path.getsize(os.path.join(folder, "avatar.bin"))


@needs_browser
def test_page_matches_runtime_render(browser, served):
    from dwg.runtime.avatar import Avatar
    folder, url = served
    open_page(browser, url)
    avatar = Avatar.load(sample_paths()[0])
    fps = json.load(open(os.path.join(folder, "avatar.json")))["fps"]
    motion = resample(load_motion(sample_paths()[1]), fps)
    posed = avatar.pose(motion.params(FRAME, FRAME + 1, avatar.num_expression))
    cameras = [avatar.front_camera(SIZE)]
    lo, hi = avatar.bounds
    cameras.append(spherical_camera(2.2, 60.0, 75.0, 35.0, 0.5 * (lo + hi), SIZE, SIZE))
    for cam, bg in zip(cameras, [(1.0, 1.0, 1.0), (0.1, 0.2, 0.3)]):
        ref = avatar.render(posed, 0, cam, background=bg)
        got = capture(browser, FRAME, cam, bg)
        assert got.shape == ref.shape
        # Not a blank page: the avatar covers a good part of the frame in both images.
        assert (np.abs(ref.astype(int) - (np.array(bg) * 255).astype(int)).sum(-1) > 30).mean() > 0.05
        assert psnr(got, ref) >= 30.0, f"page vs dwg.runtime: {psnr(got, ref):.1f} dB"
    # A different frame really is different (the hook moves the pose).
    other = capture(browser, 5, cameras[0])
    assert psnr(other, avatar.render(posed, 0, cameras[0])) < 30.0
    severe = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert not severe, severe
    assert browser.execute_script("return dwg.errors") == []


def mlp_deform_graph(num_layers=4, width=64, seed=0, position_scale=0.02, scale_scale=0.001) -> bytes:
    """An NRDeform graph with the trained one's per-frame shape: a leaky-ReLU MLP of ``num_layers``
    layers of ``width`` on [canonical position, body pose] (the first layer split into a per-Gaussian
    and a per-frame part, as dwg.train.avatar.nrdeform's static/pose split) and three linear heads;
    random weights. Positions (N, 3), body_pose (F, 63) -> offsets (F, N, 3/3/4)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from dwg.runtime.graphs import NRDEFORM_INPUTS, NRDEFORM_OUTPUTS
    rng = np.random.default_rng(seed)
    inits, nodes = [], []

    def const(name, a):
        inits.append(numpy_helper.from_array(np.asarray(a, np.float32) if a.dtype != np.int64 else a, name))
        return name

    def dense(x, n_in, n_out, name, gain=1.0):
        w = const(name + "_w", gain * rng.normal(0, 1 / np.sqrt(n_in), (n_in, n_out)))
        b = const(name + "_b", 0.1 * gain * rng.normal(0, 1, n_out))
        nodes.extend([helper.make_node("MatMul", [x, w], [name + "_mm"]), helper.make_node("Add", [name + "_mm", b], [name])])
        return name

    positions, pose = NRDEFORM_INPUTS
    a = dense(positions, 3, width, "static")
    b = dense(pose, 63, width, "pose")
    nodes += [helper.make_node("Unsqueeze", [b, const("axis1", np.array([1], np.int64))], ["pose_f1"]),
              helper.make_node("Add", [a, "pose_f1"], ["pre0"]), helper.make_node("LeakyRelu", ["pre0"], ["h0"], alpha=0.01)]
    h = "h0"
    for i in range(1, num_layers):
        nodes.append(helper.make_node("LeakyRelu", [dense(h, width, width, f"l{i}")], [f"h{i}"], alpha=0.01))
        h = f"h{i}"
    for out, n, scale in zip(NRDEFORM_OUTPUTS, (3, 3, 4), (position_scale, scale_scale, 0.05)):
        nodes.append(helper.make_node("Identity", [dense(h, width, n, out + "_lin", scale)], [out]))
    g = helper.make_graph(nodes, "mlp_deform", [helper.make_tensor_value_info(positions, TensorProto.FLOAT, ["N", 3]),
                                                 helper.make_tensor_value_info(pose, TensorProto.FLOAT, ["F", 63])],
                          [helper.make_tensor_value_info(o, TensorProto.FLOAT, ["F", "N", n])
                           for o, n in zip(NRDEFORM_OUTPUTS, (3, 3, 4))], inits)
    return onnx.helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=8).SerializeToString()


NPM = shutil.which("npm")


@needs_browser
@pytest.mark.skipif(not NPM, reason="npm is not installed (Debian: apt-get install npm): the page's "
                    "onnxruntime-web comes from it")
def test_view_dependent_colour_and_nrdeform_match_runtime(browser, tmp_path):
    """An SH degree 3 avatar from two sides, in the worker and on the page's thread; then with a
    pose-dependent NRDeform graph run by onnxruntime-web in the page vs dwg.runtime's onnxruntime."""
    from dwg.runtime.avatar import Avatar
    from dwg.runtime.graphs import GRAPH_INTERFACES
    from dwg.usd import GraphRecord, write_avatar
    asset = sh3_asset()
    write_avatar(asset, tmp_path / "sh3.usdz")
    asset.graphs = dict(asset.graphs, nrdeform=GraphRecord(mlp_deform_graph(), GRAPH_INTERFACES["nrdeform"]))
    write_avatar(asset, tmp_path / "sh3_deformed.usdz")
    folder = export_web(tmp_path / "site", tmp_path / "sh3_deformed.usdz", [sample_paths()[1]], nrdeform=True)
    assert sorted(os.listdir(os.path.join(folder, "vendor"))) == ["ort-wasm-simd-threaded.mjs",
                                                                    "ort-wasm-simd-threaded.wasm", "ort.wasm.min.js"]
    sh3, deformed, flat = (Avatar.load(p) for p in (tmp_path / "sh3.usdz", tmp_path / "sh3_deformed.usdz",
                                                      sample_paths()[0]))
    motion = resample(load_motion(sample_paths()[1]), 30.0)
    params = motion.params(FRAME, FRAME + 1, sh3.num_expression)
    lo, hi = sh3.bounds
    cameras = [sh3.front_camera(SIZE), spherical_camera(2.2, 120.0, 70.0, 35.0, 0.5 * (lo + hi), SIZE, SIZE)]
    posed = sh3.pose(params)
    refs = [sh3.render(posed, 0, cam) for cam in cameras]
    ref_deformed = deformed.render(deformed.pose(params), 0, cameras[0])
    # Both show: degree 0 alone and the undeformed avatar are far from their references.
    assert psnr(flat.render(flat.pose(params), 0, cameras[0]), refs[0]) < 25.0
    assert psnr(refs[0], ref_deformed) < 28.0
    server, url = serve(folder)
    try:
        open_page(browser, url)
        assert browser.execute_script("return [dwg.stats.worker, dwg.meta.sh_degree, dwg.stats.nrdeform]") == [True, 3, False]
        for cam, ref in zip(cameras, refs):
            got = capture(browser, FRAME, cam)
            assert psnr(got, ref) >= 30.0, f"page vs dwg.runtime, SH 3: {psnr(got, ref):.1f} dB"
        browser.execute_script("return dwg.setNRDeform(true)")
        got = capture(browser, FRAME, cameras[0])
        assert psnr(got, ref_deformed) >= 30.0, f"page with NRDeform vs dwg.runtime: {psnr(got, ref_deformed):.1f} dB"
        open_page(browser, url + "?worker=0")
        assert browser.execute_script("return dwg.stats.worker") is False
        got = capture(browser, FRAME, cameras[1])
        assert psnr(got, refs[1]) >= 30.0, f"page thread vs dwg.runtime, SH 3: {psnr(got, refs[1]):.1f} dB"
    finally:
        server.shutdown()
    assert browser.execute_script("return dwg.errors") == []


def run_cli(argv, capsys):
    from dwg.export.cli import main
    rc = main(argv)
    return rc, capsys.readouterr().err.strip().splitlines()


def test_cli_writes_then_replaces_its_own_folder(tmp_path, capsys):
    avatar, motion = sample_paths()
    out = tmp_path / "site"
    assert run_cli(["--web", str(out), "--avatar", avatar, "--motion", motion, "--motion", motion, "--fps", "24"],
                   capsys)[0] == 0
    manifest = json.load(open(out / "avatar.json"))
    assert [m["name"] for m in manifest["motions"]] == ["sample_motion", "sample_motion_2"]
    assert manifest["motions"][0]["frames"] == resample(load_motion(motion), 24.0).num_frames
    rows = np.fromfile(out / "motions" / "sample_motion.bin", "<f4").reshape(manifest["motions"][0]["frames"], -1)
    first = resample(load_motion(motion), 24.0).params(3, 4, manifest["num_expression"])
    np.testing.assert_array_equal(rows[3, 3:66], first["body_pose"][0])
    np.testing.assert_array_equal(rows[3, 165:168], first["transl"][0])
    assert run_cli(["--web", str(out), "--avatar", avatar], capsys)[0] == 0  # its own folder: replaced
    assert [m["name"] for m in json.load(open(out / "avatar.json"))["motions"]] == ["sample_motion"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["site"]  # no temporary folder left


def test_cli_bad_input_is_one_line_and_touches_nothing(tmp_path, capsys):
    avatar, _ = sample_paths()
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    inside = tmp_path / "old"
    shutil.copytree(foreign, inside)
    (inside / "avatar.json").write_text("{}")
    shutil.copy(avatar, inside / "a.usdz")
    cases = [(["--web", str(foreign), "--avatar", avatar], "--web"),
             (["--web", str(tmp_path / "x"), "--avatar", str(tmp_path / "none.usdz")], "none.usdz"),
             (["--web", str(tmp_path / "x"), "--avatar", avatar, "--motion", str(tmp_path / "none.npz")], "none.npz"),
             (["--web", str(inside), "--avatar", str(inside / "a.usdz")], "inside the output folder"),
             (["--web", str(tmp_path / "x")], "--avatar"),
             (["--web", str(tmp_path / "x"), "--run", str(tmp_path / "run")], "no Stage II avatar here")]
    for argv, names in cases:
        rc, err = run_cli(argv, capsys)
        assert rc == 2 and len(err) == 1 and names in err[0], (argv, err)
    assert (foreign / "notes.txt").read_text() == "keep me" and (inside / "a.usdz").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine", "old"]


@needs_browser
def test_mouse_orbit_zoom_play_and_background(browser, served):
    """Drag and wheel move the page's camera as dwg.runtime.cameras.spherical_camera places it."""
    from selenium.webdriver import ActionChains
    from selenium.webdriver.common.actions.wheel_input import ScrollOrigin
    from selenium.webdriver.common.by import By

    from dwg.runtime.avatar import Avatar
    _, url = served
    open_page(browser, url)
    browser.execute_script("return dwg.setFrame(arguments[0])", FRAME)
    start = browser.execute_script("return Object.assign({}, dwg.orbit)")
    canvas = browser.find_element(By.ID, "view")
    ActionChains(browser).move_to_element(canvas).click_and_hold().move_by_offset(-100, 30).release().perform()
    ActionChains(browser).scroll_from_origin(ScrollOrigin.from_element(canvas), 0, -400).perform()
    orbit = browser.execute_script("return dwg.orbit")
    assert orbit["azimuth"] > start["azimuth"] + 20 and orbit["elevation"] < start["elevation"] - 5
    assert orbit["radius"] < 0.9 * start["radius"]
    got = capture_current(browser)
    avatar = Avatar.load(sample_paths()[0])
    motion = resample(load_motion(sample_paths()[1]), 30.0)
    posed = avatar.pose(motion.params(FRAME, FRAME + 1, avatar.num_expression))
    lo, hi = avatar.bounds
    cam = spherical_camera(orbit["radius"], orbit["azimuth"], orbit["elevation"], 30.0, 0.5 * (lo + hi),
                           got.shape[1], got.shape[0])
    assert psnr(got, avatar.render(posed, 0, cam)) >= 30.0
    # The colour picker sets the background; play moves the timeline on.
    browser.execute_script("const b = document.getElementById('background'); b.value = '#336699';"
                           " b.dispatchEvent(new Event('input'));")
    assert capture_current(browser)[0, 0].tolist() == [0x33, 0x66, 0x99]
    browser.execute_script("document.getElementById('play').click()")
    frames = set()
    for _ in range(3):
        time.sleep(0.4)
        frames.add(browser.execute_script("return +document.getElementById('timeline').value"))
    assert len(frames) > 1
    assert not [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
