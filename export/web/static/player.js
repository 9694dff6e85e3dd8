// dwg web player: the page. skin.js's Engine skins, colours and depth-sorts the avatar every frame
// in a Web Worker (worker.js; ?worker=0 keeps it on this thread); this file draws the splats with
// WebGL2 and runs the controls. Written by `dwg-export --web`; no third-party code.
//
// Conventions are those of dwg.runtime.splatting (the Inria rasteriser's): OpenCV camera (x right,
// y down, z forward), pixel centres at (j + 0.5, i + 0.5), EWA Jacobian at x/z, y/z clamped to
// +-1.3 tan(fov/2), 2D covariance + 0.3 I, culled at camera z <= 0.2, 3-sigma radius and the
// getRect tiles it covers, alpha = min(0.99, o exp(power)), splats under 1/255 skipped, composited
// in camera-z order over the background. The one departure: the page blends back to front, so it
// has no "stop when transmittance < 1e-4" (a difference of at most ~1e-4 of a pixel's value).
//
// Hook for tests and scripts: window.dwg = {ready (Promise), setFrame(k), setMotion(i),
// setCamera(viewmat16, K9, width, height), setBackground([r, g, b]), setNRDeform(on), capture() -> PNG
// data URL, bench(n) -> per-stage ms (each a Promise), stats, orbit (the mouse camera: radius, azimuth and polar elevation in
// degrees around the canonical box's centre, fovy 30, as dwg.runtime.cameras.spherical_camera), errors}.
"use strict";
(() => {
const BLUR = 0.3, ALPHA_MAX = 0.99, FOV_CLAMP = 1.3, TILE = 16;  // NEAR, ALPHA_MIN, TEX_W: skin.js
const errors = [];
window.addEventListener("error", (e) => errors.push(String(e.message)));
window.addEventListener("unhandledrejection", (e) => errors.push(String(e.reason)));


async function fetchOk(url, kind) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}; serve the folder written by dwg-export --web`);
  return kind === "json" ? r.json() : r.arrayBuffer();
}

async function loadAvatar() {
  const meta = await fetchOk("avatar.json", "json");
  if (meta.format !== 2) throw new Error(`avatar.json: format ${meta.format} is not 2; re-export with this dwg`);
  const buf = await fetchOk("avatar.bin");
  const motions = [];
  for (const m of meta.motions) motions.push({ name: m.name, frames: m.frames, columns: m.columns,
    rows: new Float32Array(await fetchOk(m.file)) });
  return { meta, buf, motions };
}

function loadScript(src) {
  return new Promise((ok, fail) => { const s = document.createElement("script"); s.src = src; s.onload = ok;
    s.onerror = () => fail(new Error(`${src}: did not load; re-export with --nrdeform`)); document.head.appendChild(s); });
}

// The per-frame work (skin.js's Engine) in a Web Worker (default) or, with ?worker=0, on this
// thread; either way an object with async frame(...) and setDeform(on).
async function startEngine(meta, buf, motions) {
  if (new URLSearchParams(location.search).get("worker") === "0") {
    const engine = new Engine(meta, buf, motions, null);
    return { inWorker: false, shape: engine.shape, color: engine.color,
      frame: (motion, frame, view, fresh) => engine.frame(motion, frame, view, fresh),
      async setDeform(on) {
        if (on && !engine.deform) { if (typeof ort === "undefined") await loadScript("vendor/ort.wasm.min.js");
          engine.deform = await makeDeform(meta); }
        engine.useDeform = on;
      } };
  }
  const worker = new Worker("worker.js");
  const pending = new Map();  // request id -> {ok, fail}; the worker answers each with its id
  let id = 0;
  const ask = (msg) => new Promise((ok, fail) => { msg.id = ++id; pending.set(msg.id, { ok, fail }); worker.postMessage(msg); });
  worker.onmessage = (e) => {
    const p = pending.get(e.data.id);
    pending.delete(e.data.id);
    if (e.data.type === "error") { p ? p.fail(new Error(e.data.message)) : errors.push(e.data.message); }
    else if (p) p.ok(e.data);
  };
  worker.onerror = (e) => { const m = `worker.js: ${e.message}`; errors.push(m); for (const p of pending.values()) p.fail(new Error(m)); pending.clear(); };
  const ready = await ask({ type: "init", meta, buf, motions: motions.map((m) => ({ frames: m.frames, columns: m.columns, rows: m.rows })) });
  return { inWorker: true, shape: ready.shape, color: ready.color,
    frame: (motion, frame, view, fresh) => ask({ type: "frame", motion, frame, view: Array.from(view), fresh }),
    setDeform: (on) => ask({ type: "deform", on }) };
}


// ------------------------------------------------------------------ WebGL2 splatting

const VS = `#version 300 es
precision highp float; precision highp int; precision highp sampler2D;
uniform sampler2D uPos, uRot, uShape, uColor;
uniform highp usampler2D uOrder;  // splat slot -> Gaussian, back to front
uniform mat4 uView;   // world -> camera (OpenCV axes)
uniform vec4 uK;      // fx, fy, cx, cy
uniform vec2 uSize;   // width, height in pixels
flat out vec2 vMean; flat out vec3 vConic; flat out vec4 vColor;
void cull() { gl_Position = vec4(0.0, 0.0, 2.0, 1.0); }
void main() {
  // Six vertices per splat from gl_VertexID, no instancing (SwiftShader pays per instance).
  int slot = gl_VertexID / 6, c = gl_VertexID - 6 * slot;
  uint aIndex = texelFetch(uOrder, ivec2(slot % ${TEX_W}, slot / ${TEX_W}), 0).r;
  ivec2 tc = ivec2(int(aIndex % ${TEX_W}u), int(aIndex / ${TEX_W}u));
  vec3 m = texelFetch(uPos, tc, 0).xyz;
  vec4 q = texelFetch(uRot, tc, 0);
  vec4 so = texelFetch(uShape, tc, 0);
  vec3 p = (uView * vec4(m, 1.0)).xyz;
  if (!(p.z > ${NEAR})) { cull(); return; }
  float u = uK.x * p.x / p.z + uK.z, v = uK.y * p.y / p.z + uK.w;
  float limx = ${FOV_CLAMP} * uSize.x / (2.0 * uK.x), limy = ${FOV_CLAMP} * uSize.y / (2.0 * uK.y);
  float tx = clamp(p.x / p.z, -limx, limx), ty = clamp(p.y / p.z, -limy, limy);
  float qn = length(q);
  q = qn > 0.0 ? q / qn : vec4(1.0, 0.0, 0.0, 0.0);
  float w = q.x, x = q.y, y = q.z, z = q.w;
  mat3 R = mat3(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y),
                2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x),
                2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y));  // columns
  mat3 M = R * mat3(so.x, 0.0, 0.0, 0.0, so.y, 0.0, 0.0, 0.0, so.z);
  vec3 w0 = vec3(uView[0][0], uView[1][0], uView[2][0]);  // rows of the view rotation
  vec3 w1 = vec3(uView[0][1], uView[1][1], uView[2][1]);
  vec3 w2 = vec3(uView[0][2], uView[1][2], uView[2][2]);
  vec3 j0 = uK.x / p.z * (w0 - tx * w2), j1 = uK.y / p.z * (w1 - ty * w2);
  vec3 a0 = j0 * M, a1 = j1 * M;
  float cxx = dot(a0, a0) + ${BLUR}, cxy = dot(a0, a1), cyy = dot(a1, a1) + ${BLUR};
  float det = cxx * cyy - cxy * cxy;
  if (!(det > 0.0)) { cull(); return; }
  float mid = 0.5 * (cxx + cyy);
  float rad = ceil(3.0 * sqrt(mid + sqrt(max(0.1, mid * mid - det))));
  vec2 grid = ceil(uSize / ${TILE}.0);
  vec2 lo = clamp(floor((vec2(u, v) - 0.5 - rad) / ${TILE}.0), vec2(0.0), grid);
  vec2 hi = clamp(floor((vec2(u, v) - 0.5 + rad + ${TILE - 1}.0) / ${TILE}.0), vec2(0.0), grid);
  if (hi.x <= lo.x || hi.y <= lo.y) { cull(); return; }
  // The getRect tiles cut to the box outside which alpha < 1/255 (every pixel there is skipped).
  float reach = 2.0 * (log(255.0 * max(so.w, ${ALPHA_MIN})) + 1e-3);
  vec2 ext = sqrt(reach * vec2(cxx, cyy)) * (1.0 + 1e-4) + 1e-3;
  vec2 b0 = max(vec2(u, v) - ext, lo * ${TILE}.0), b1 = min(vec2(u, v) + ext, hi * ${TILE}.0);
  if (b1.x <= b0.x || b1.y <= b0.y) { cull(); return; }
  int k = c < 3 ? c : c - 2;  // triangles (0, 1, 2) and (1, 2, 3) of the box's corners
  vec2 corner = vec2(float(k & 1), float(k >> 1));
  vec2 pix = mix(b0, b1, corner);
  gl_Position = vec4(2.0 * pix.x / uSize.x - 1.0, 1.0 - 2.0 * pix.y / uSize.y, 0.0, 1.0);
  vMean = vec2(u, v);
  vConic = vec3(cyy, -cxy, cxx) / det;
  vColor = vec4(texelFetch(uColor, tc, 0).rgb, so.w);
}`;

const FS = `#version 300 es
precision highp float;
uniform vec2 uSize;
flat in vec2 vMean; flat in vec3 vConic; flat in vec4 vColor;
out vec4 outColor;
void main() {
  vec2 d = vMean - vec2(gl_FragCoord.x, uSize.y - gl_FragCoord.y);  // rows counted from the top
  float power = -0.5 * (vConic.x * d.x * d.x + vConic.z * d.y * d.y) - vConic.y * d.x * d.y;
  if (power > 0.0) discard;
  float alpha = min(${ALPHA_MAX}, vColor.a * exp(power));
  if (alpha < ${ALPHA_MIN}) discard;
  outColor = vec4(vColor.rgb * alpha, alpha);
}`;

// Copies the float accumulation target to the canvas (clamped; the 8-bit store rounds).
const BLIT_VS = `#version 300 es
void main() { vec2 p = vec2(float((gl_VertexID & 1) * 4 - 1), float((gl_VertexID >> 1) * 4 - 1)); gl_Position = vec4(p, 0.0, 1.0); }`;
const BLIT_FS = `#version 300 es
precision highp float;
uniform sampler2D uImage;
out vec4 outColor;
void main() { outColor = vec4(clamp(texelFetch(uImage, ivec2(gl_FragCoord.xy), 0).rgb, 0.0, 1.0), 1.0); }`;

function program(gl, vs, fs) {
  const p = gl.createProgram();
  for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src); gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error("shader: " + gl.getShaderInfoLog(s));
    gl.attachShader(p, s);
  }
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error("program: " + gl.getProgramInfoLog(p));
  return p;
}

// A texture read with texelFetch only (float32 is not filterable: a mipmap filter would leave it incomplete).
function target(gl, format, w, h) {
  const t = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, t);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  gl.texStorage2D(gl.TEXTURE_2D, 1, format, w, h);
  return t;
}

class Splatter {
  constructor(canvas, G, rows) {
    const gl = canvas.getContext("webgl2", { antialias: false, alpha: false, depth: false, premultipliedAlpha: false });
    if (!gl) throw new Error("this browser has no WebGL2; use a current Chrome, Edge, Firefox or Safari");
    this.gl = gl; this.canvas = canvas; this.rows = rows;
    // A float target: 8-bit blending would round after every one of a pixel's hundreds of splats.
    // ?target=f16 or ?target=u8 (straight to the canvas) trade precision for speed on weak GPUs.
    this.mode = new URLSearchParams(location.search).get("target") || "f32";
    this.floatTarget = this.mode !== "u8" && !!gl.getExtension("EXT_color_buffer_float");
    this.prog = program(gl, VS, FS);
    this.blit = program(gl, BLIT_VS, BLIT_FS);
    this.tex = {};
    for (const name of ["uPos", "uRot", "uShape", "uColor"]) {
      this.tex[name] = target(gl, gl.RGBA32F, TEX_W, rows);
    }
    this.tex.uOrder = target(gl, gl.R32UI, TEX_W, rows);
    this.emptyVao = gl.createVertexArray();
  }

  upload(name, data) {
    const gl = this.gl;
    gl.bindTexture(gl.TEXTURE_2D, this.tex[name]);
    gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, TEX_W, this.rows, gl.RGBA, gl.FLOAT, data);
  }

  resize(w, h) {
    const gl = this.gl;
    if (this.canvas.width !== w || this.canvas.height !== h) { this.canvas.width = w; this.canvas.height = h; }
    if (!this.floatTarget || (this.fbw === w && this.fbh === h)) return;
    if (this.fb) { gl.deleteFramebuffer(this.fb); gl.deleteTexture(this.fbTex); }
    this.fbTex = target(gl, this.mode === "f16" ? gl.RGBA16F : gl.RGBA32F, w, h);
    this.fb = gl.createFramebuffer();
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.fb);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, this.fbTex, 0);
    if (gl.checkFramebufferStatus(gl.FRAMEBUFFER) !== gl.FRAMEBUFFER_COMPLETE || !gl.getExtension("EXT_float_blend")) {
      // No blendable float32 target: fall back to half floats, else to the canvas itself.
      gl.bindTexture(gl.TEXTURE_2D, null); gl.deleteTexture(this.fbTex);
      this.fbTex = target(gl, gl.RGBA16F, w, h);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, this.fbTex, 0);
      if (gl.checkFramebufferStatus(gl.FRAMEBUFFER) !== gl.FRAMEBUFFER_COMPLETE) this.floatTarget = false;
    }
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    this.fbw = w; this.fbh = h;
  }

  draw(order, count, view, K, w, h, bg) {
    const gl = this.gl;
    this.resize(w, h);
    gl.bindTexture(gl.TEXTURE_2D, this.tex.uOrder);
    const full = Math.floor(count / TEX_W), rest = count - full * TEX_W;
    if (full) gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, TEX_W, full, gl.RED_INTEGER, gl.UNSIGNED_INT, order.subarray(0, full * TEX_W));
    if (rest) gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, full, rest, 1, gl.RED_INTEGER, gl.UNSIGNED_INT, order.subarray(full * TEX_W, count));
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.floatTarget ? this.fb : null);
    gl.viewport(0, 0, w, h);
    gl.clearColor(bg[0], bg[1], bg[2], 1);
    gl.clear(gl.COLOR_BUFFER_BIT);
    gl.useProgram(this.prog);
    let unit = 0;
    for (const [name, t] of Object.entries(this.tex)) {
      gl.activeTexture(gl.TEXTURE0 + unit); gl.bindTexture(gl.TEXTURE_2D, t);
      gl.uniform1i(gl.getUniformLocation(this.prog, name), unit++);
    }
    const colMajor = new Float32Array(16);
    for (let r = 0; r < 4; r++) for (let c = 0; c < 4; c++) colMajor[4 * c + r] = view[4 * r + c];
    gl.uniformMatrix4fv(gl.getUniformLocation(this.prog, "uView"), false, colMajor);
    gl.uniform4f(gl.getUniformLocation(this.prog, "uK"), K[0], K[4], K[2], K[5]);
    gl.uniform2f(gl.getUniformLocation(this.prog, "uSize"), w, h);
    gl.enable(gl.BLEND);
    gl.blendFunc(gl.ONE, gl.ONE_MINUS_SRC_ALPHA);  // back to front over the background
    gl.bindVertexArray(this.emptyVao);
    gl.drawArrays(gl.TRIANGLES, 0, 6 * count);
    gl.bindVertexArray(null);
    gl.disable(gl.BLEND);
    if (this.floatTarget) {
      gl.bindFramebuffer(gl.FRAMEBUFFER, null);
      gl.useProgram(this.blit);
      gl.activeTexture(gl.TEXTURE0); gl.bindTexture(gl.TEXTURE_2D, this.fbTex);
      gl.uniform1i(gl.getUniformLocation(this.blit, "uImage"), 0);
      gl.bindVertexArray(this.emptyVao);
      gl.drawArrays(gl.TRIANGLES, 0, 3);
      gl.bindVertexArray(null);
    }
  }
}

// ------------------------------------------------------------------ cameras (dwg.runtime.cameras)

function lookAt(eye, target) {
  const f = [target[0] - eye[0], target[1] - eye[1], target[2] - eye[2]];
  const nf = Math.hypot(...f); f[0] /= nf; f[1] /= nf; f[2] /= nf;
  let r = [-f[2], 0, f[0]];  // forward x up(0, 1, 0)
  if (Math.hypot(...r) < 1e-9) r = [1, 0, 0];
  const nr = Math.hypot(...r); r = r.map((x) => x / nr);
  const d = [f[1] * r[2] - f[2] * r[1], f[2] * r[0] - f[0] * r[2], f[0] * r[1] - f[1] * r[0]];
  const V = new Float64Array(16);
  [r, d, f].forEach((row, i) => { V[4 * i] = row[0]; V[4 * i + 1] = row[1]; V[4 * i + 2] = row[2];
    V[4 * i + 3] = -(row[0] * eye[0] + row[1] * eye[1] + row[2] * eye[2]); });
  V[15] = 1;
  return V;
}

// ------------------------------------------------------------------ the page

async function main() {
  const canvas = document.getElementById("view");
  const { meta, buf, motions } = await loadAvatar();
  const G = meta.num_free + meta.num_bound, rows = Math.ceil(G / TEX_W);
  const engine = await startEngine(meta, buf, motions), gl = new Splatter(canvas, G, rows);
  gl.upload("uShape", engine.shape); gl.upload("uColor", engine.color);

  const [lo, hi] = meta.bounds, fovy = 30;
  const target = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])];
  const orbit = { radius: 0.6 * (hi[1] - lo[1]) / Math.tan(fovy * Math.PI / 360) + 0.5, azimuth: 0, elevation: 90 };
  const state = { motion: 0, frame: 0, playing: true, fixed: null, bg: [1, 1, 1], t0: performance.now(), f0: 0 };
  const stats = { fps: 0, skin_ms: 0, deform_ms: 0, sh_ms: 0, sort_ms: 0, draw_ms: 0, gaussians: G, worker: engine.inWorker,
    sh_degree: meta.sh_degree, nrdeform: false };

  function camera() {
    if (state.fixed) return state.fixed;
    const w = Math.max(1, Math.round(canvas.clientWidth)), h = Math.max(1, Math.round(canvas.clientHeight));
    const th = orbit.elevation * Math.PI / 180, ph = orbit.azimuth * Math.PI / 180, r = orbit.radius;
    const eye = [target[0] + r * Math.sin(th) * Math.sin(ph), target[1] + r * Math.cos(th), target[2] + r * Math.sin(th) * Math.cos(ph)];
    const f = 0.5 * h / Math.tan(fovy * Math.PI / 360);
    return { view: lookAt(eye, target), K: [f, 0, 0.5 * w, 0, f, 0.5 * h, 0, 0, 1], width: w, height: h };
  }

  // One frame: the engine poses, colours and sorts it (off this thread in a worker), then this
  // thread uploads and draws. Calls are chained so one request is in flight at a time; calls
  // made before a queued frame starts share it (it reads the state when it starts).
  let chain = Promise.resolve(), queued = null;
  function render(sync, fresh) {
    if (queued) { queued.sync ||= !!sync; queued.fresh ||= !!fresh; return queued.promise; }
    const q = queued = { sync: !!sync, fresh: !!fresh };
    const run = async () => {
      queued = null;
      const m = motions[state.motion], cam = camera(), k = Math.min(state.frame, m.frames - 1);
      const r = await engine.frame(state.motion, k, cam.view, q.fresh);
      const t0 = performance.now();
      if (r.pos) { gl.upload("uPos", r.pos); gl.upload("uRot", r.rot); }
      if (r.shape) gl.upload("uShape", r.shape);
      if (r.color) gl.upload("uColor", r.color);
      gl.draw(r.order, r.count, cam.view, cam.K, cam.width, cam.height, state.bg);
      if (q.sync) gl.gl.readPixels(0, 0, 1, 1, gl.gl.RGBA, gl.gl.UNSIGNED_BYTE, new Uint8Array(4));  // wait for the GPU
      const t = { skin_ms: r.skin_ms, deform_ms: r.deform_ms, sh_ms: r.sh_ms, sort_ms: r.sort_ms, draw_ms: performance.now() - t0 };
      const e = 0.1;
      for (const n of Object.keys(t)) stats[n] += e * (t[n] - stats[n]);
      return t;
    };
    q.promise = chain.then(run);
    chain = q.promise.catch(() => {});
    return q.promise;
  }

  // Controls
  const $ = (id) => document.getElementById(id);
  const playBtn = $("play"), timeline = $("timeline"), picker = $("motion"), fpsLabel = $("fps"), deformBox = $("nrdeform");
  motions.forEach((m, i) => { const o = document.createElement("option"); o.value = i; o.textContent = `${m.name} (${m.frames} frames)`; picker.appendChild(o); });
  function setMotion(i) { state.motion = i; state.frame = 0; timeline.max = motions[i].frames - 1; picker.value = i; state.t0 = performance.now(); state.f0 = 0; }
  setMotion(0);
  playBtn.onclick = () => { state.playing = !state.playing; playBtn.textContent = state.playing ? "Pause" : "Play"; state.t0 = performance.now(); state.f0 = state.frame; };
  timeline.oninput = () => { state.frame = +timeline.value; state.playing = false; playBtn.textContent = "Play"; };
  picker.onchange = () => setMotion(+picker.value);
  $("background").oninput = (e) => { const v = e.target.value; state.bg = [1, 3, 5].map((i) => parseInt(v.slice(i, i + 2), 16) / 255); };
  async function setDeform(on) {
    if (on && !meta.nrdeform) throw new Error("avatar.json: this folder has no NRDeform graph; re-export with dwg-export --web ... --nrdeform");
    const p = chain.then(() => engine.setDeform(on));  // between two frames, never during one
    chain = p.catch(() => {});
    await p; stats.nrdeform = on; deformBox.checked = on;
  }
  deformBox.parentElement.hidden = !meta.nrdeform;
  deformBox.onchange = () => setDeform(deformBox.checked).catch((e) => { errors.push(String(e.message)); fpsLabel.textContent = e.message; });
  let drag = null;
  canvas.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); state.fixed = null; });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    orbit.azimuth -= 0.4 * (e.clientX - drag[0]);
    orbit.elevation = Math.min(179, Math.max(1, orbit.elevation - 0.4 * (e.clientY - drag[1])));
    drag = [e.clientX, e.clientY];
  });
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); state.fixed = null; orbit.radius = Math.min(50, Math.max(0.3, orbit.radius * Math.exp(0.001 * e.deltaY))); }, { passive: false });

  // The animation loop asks for the next frame only when the last one is drawn (a slow engine
  // drops frames instead of queueing them).
  let frames = 0, tFps = performance.now(), inFlight = false, drawnKey = null, drawnFixed = null;
  function tick(now) {
    const m = motions[state.motion];
    if (state.playing) {
      state.frame = (state.f0 + Math.floor((now - state.t0) * meta.fps / 1000)) % m.frames;
      timeline.value = state.frame;
    }
    // Nothing changed since the last drawn frame (paused, camera still): draw nothing.
    const key = [state.motion, state.frame, state.bg, stats.nrdeform, state.fixed ? "fixed" : Object.values(orbit),
      canvas.clientWidth, canvas.clientHeight].join();
    if (!inFlight && (key !== drawnKey || state.fixed !== drawnFixed)) {
      inFlight = true; drawnKey = key; drawnFixed = state.fixed;
      render(false).then(() => { frames++; }, (e) => errors.push(String(e.message))).finally(() => { inFlight = false; });
    }
    if (now - tFps > 1000) {
      stats.fps = 1000 * frames / (now - tFps); frames = 0; tFps = now;
      fpsLabel.textContent = `${stats.fps.toFixed(1)} fps · skin ${stats.skin_ms.toFixed(1)}` +
        (meta.sh_degree ? ` · SH ${stats.sh_ms.toFixed(1)}` : "") + (stats.nrdeform ? ` · NRDeform ${stats.deform_ms.toFixed(1)}` : "") +
        ` · sort ${stats.sort_ms.toFixed(1)} · upload+submit ${stats.draw_ms.toFixed(1)} ms${engine.inWorker ? " (worker)" : ""} · ${G} splats`;
    }
    requestAnimationFrame(tick);
  }
  requestAnimationFrame(tick);

  // Hook calls return Promises (WebDriver's execute_script waits for them).
  Object.assign(window.dwg, {
    meta, stats, orbit, motions: motions.map((m) => ({ name: m.name, frames: m.frames })),
    setFrame(k) { state.playing = false; playBtn.textContent = "Play"; state.frame = k; timeline.value = k; return render(true); },
    setMotion(i) { setMotion(i); return render(true); },
    setCamera(view, K, width, height) { state.fixed = { view: Float64Array.from(view), K: Array.from(K), width, height };
      Object.assign(canvas.style, { flex: "none", width: width + "px", height: height + "px" }); return render(true); },
    setBackground(rgb) { state.bg = Array.from(rgb); return render(true); },
    async setNRDeform(on) { await setDeform(on); return render(true); },
    play() { if (!state.playing) playBtn.onclick(); },
    // The canvas read in the same task as its draw (the drawing buffer is not preserved after).
    capture() { return render(true).then(() => canvas.toDataURL("image/png")); },
    async bench(n) {
      const acc = { skin_ms: 0, deform_ms: 0, sh_ms: 0, sort_ms: 0, draw_ms: 0, frame_ms: 0 };
      for (let i = 0; i < n; i++) {
        state.frame = (state.frame + 1) % motions[state.motion].frames;
        const t0 = performance.now(), t = await render(true, true);
        acc.frame_ms += (performance.now() - t0) / n;
        for (const k of Object.keys(t)) acc[k] += t[k] / n;
      }
      return acc;
    },
  });
}

window.dwg = { errors };
window.dwg.ready = main().then(() => true, (e) => { errors.push(String(e && e.message || e)); console.error(e); document.getElementById("fps").textContent = String(e && e.message || e); throw e; });
})();
