// dwg web player: skins a dwg avatar every frame on the CPU (plain JS, typed arrays), depth-sorts it
// and splats it with WebGL2. Written by `dwg-export --web`; no third-party code.
//
// Conventions are those of dwg.runtime.splatting (the Inria rasteriser's): OpenCV camera (x right,
// y down, z forward), pixel centres at (j + 0.5, i + 0.5), EWA Jacobian at x/z, y/z clamped to
// +-1.3 tan(fov/2), 2D covariance + 0.3 I, culled at camera z <= 0.2, 3-sigma radius and the
// getRect tiles it covers, alpha = min(0.99, o exp(power)), splats under 1/255 skipped, composited
// in camera-z order over the background. The one departure: the page blends back to front, so it
// has no "stop when transmittance < 1e-4" (a difference of at most ~1e-4 of a pixel's value).
//
// Hook for tests and scripts: window.dwg = {ready (Promise), setFrame(k), setMotion(i),
// setCamera(viewmat16, K9, width, height), setBackground([r, g, b]), capture() -> PNG data URL,
// bench(n) -> per-stage ms, stats, orbit (the mouse camera: radius, azimuth and polar elevation in
// degrees around the canonical box's centre, fovy 30, as dwg.runtime.cameras.spherical_camera), errors}.
"use strict";
(() => {
const BLUR = 0.3, NEAR = 0.2, ALPHA_MAX = 0.99, ALPHA_MIN = 1 / 255, FOV_CLAMP = 1.3, TILE = 16;
const SH_C0 = 0.28209479177387814;  // colour = max(0, 0.5 + SH_C0 dc), dwg.runtime.splatting's degree 0
const TEX_W = 4096;  // texels per row of the per-Gaussian textures
const errors = [];
window.addEventListener("error", (e) => errors.push(String(e.message)));
window.addEventListener("unhandledrejection", (e) => errors.push(String(e.reason)));

// ------------------------------------------------------------------ loading

let F16 = null;
function f16Table() {
  if (F16) return F16;
  F16 = new Float32Array(65536);
  for (let h = 0; h < 65536; h++) {
    const s = h & 0x8000 ? -1 : 1, e = (h >> 10) & 31, f = h & 1023;
    F16[h] = e === 0 ? s * f * 2 ** -24 : e === 31 ? (f ? NaN : s * Infinity) : s * (1 + f / 1024) * 2 ** (e - 15);
  }
  return F16;
}

function view(buf, spec) {
  const n = spec.shape.reduce((a, b) => a * b, 1), o = spec.offset;
  switch (spec.dtype) {
    case "float32": return new Float32Array(buf, o, n);
    case "float16": { const t = f16Table(), u = new Uint16Array(buf, o, n), out = new Float32Array(n);
      for (let i = 0; i < n; i++) out[i] = t[u[i]]; return out; }
    case "uint32": return new Uint32Array(buf, o, n);
    case "uint8": return new Uint8Array(buf, o, n);
    default: throw new Error(`avatar.json: array dtype ${spec.dtype} is not one this page reads; re-export`);
  }
}

async function fetchOk(url, kind) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}; serve the folder written by dwg-export --web`);
  return kind === "json" ? r.json() : r.arrayBuffer();
}

async function loadAvatar() {
  const meta = await fetchOk("avatar.json", "json");
  if (meta.format !== 1) throw new Error(`avatar.json: format ${meta.format} is not 1; re-export with this dwg`);
  const buf = await fetchOk("avatar.bin");
  const A = {};
  for (const [name, spec] of Object.entries(meta.arrays)) A[name] = view(buf, spec);
  A.freeK = meta.arrays.free_joint_indices.shape[1];
  A.partK = meta.arrays.part_joint_indices.shape[1];
  A.numParts = meta.arrays.part_points.shape[0];
  A.numTris = meta.arrays.bound_triangles.shape[0];
  const motions = [];
  for (const m of meta.motions) motions.push({ name: m.name, frames: m.frames, columns: m.columns,
    rows: new Float32Array(await fetchOk(m.file)) });
  return { meta, A, motions };
}

// ------------------------------------------------------------------ skinning (the graph's maths)

// Unit wxyz quaternion of the 3x3 m (row-major, 9 numbers at m[o..]): Shepperd's branch on the
// largest diagonal term, written to out[p..p+3].
function quatFromMat(m00, m01, m02, m10, m11, m12, m20, m21, m22, out, p) {
  const t0 = 1 + m00 + m11 + m22, t1 = 1 + m00 - m11 - m22, t2 = 1 - m00 + m11 - m22, t3 = 1 - m00 - m11 + m22;
  let w, x, y, z;
  if (t0 >= t1 && t0 >= t2 && t0 >= t3) { w = t0; x = m21 - m12; y = m02 - m20; z = m10 - m01; }
  else if (t1 >= t2 && t1 >= t3) { w = m21 - m12; x = t1; y = m10 + m01; z = m02 + m20; }
  else if (t2 >= t3) { w = m02 - m20; x = m10 + m01; y = t2; z = m21 + m12; }
  else { w = m10 - m01; x = m02 + m20; y = m21 + m12; z = t3; }
  const n = 1 / Math.max(Math.sqrt(w * w + x * x + y * y + z * z), 1e-20);
  out[p] = w * n; out[p + 1] = x * n; out[p + 2] = y * n; out[p + 3] = z * n;
}

// L = sum over k of w[k0 + k] S[idx[k0 + k]]: K skinning transforms (3x4, row-major) blended.
function blend(S, idx, w, k0, K, L) {
  let l0 = 0, l1 = 0, l2 = 0, l3 = 0, l4 = 0, l5 = 0, l6 = 0, l7 = 0, l8 = 0, l9 = 0, l10 = 0, l11 = 0;
  for (let k = k0, e = k0 + K; k < e; k++) {
    const c = w[k];
    if (c === 0) continue;
    const s = 12 * idx[k];
    l0 += c * S[s]; l1 += c * S[s + 1]; l2 += c * S[s + 2]; l3 += c * S[s + 3];
    l4 += c * S[s + 4]; l5 += c * S[s + 5]; l6 += c * S[s + 6]; l7 += c * S[s + 7];
    l8 += c * S[s + 8]; l9 += c * S[s + 9]; l10 += c * S[s + 10]; l11 += c * S[s + 11];
  }
  L[0] = l0; L[1] = l1; L[2] = l2; L[3] = l3; L[4] = l4; L[5] = l5; L[6] = l6; L[7] = l7;
  L[8] = l8; L[9] = l9; L[10] = l10; L[11] = l11;
}

class Skinner {
  constructor(meta, A) {
    this.meta = meta; this.A = A;
    const J = meta.joints, G = meta.num_free + meta.num_bound;
    this.G = G;
    this.rows = Math.ceil(G / TEX_W);
    this.world = new Float64Array(J * 16);  // posed joint-to-world, row-major 4x4
    this.S = new Float64Array(J * 12);      // skinning transforms, rows 0..2 of world * bind^-1
    this.verts = new Float64Array(A.numParts * 3);
    this.q = new Float64Array(4);
    this.L = new Float64Array(12);  // one blended 3x4 transform
    this.qtri = new Float32Array(A.numTris * 4);
    this.vposed = new Float32Array(A.numParts * 3);
    this.pos = new Float32Array(this.rows * TEX_W * 4);
    this.rot = new Float32Array(this.rows * TEX_W * 4);
  }

  kinematics(row) {
    const { A, world, S } = this, par = this.meta.parents, J = this.meta.joints, rj = A.rest_joints, B = A.bind_inverse;
    for (let j = 0; j < J; j++) {
      const vx = row[3 * j], vy = row[3 * j + 1], vz = row[3 * j + 2];
      const ang = Math.max(Math.sqrt(vx * vx + vy * vy + vz * vz), 1e-12);
      const x = vx / ang, y = vy / ang, z = vz / ang, s = Math.sin(ang), c1 = 1 - Math.cos(ang);
      // R = I + s K + (1 - c) K^2 with K the cross-product matrix of the unit axis
      const R = [1 - c1 * (y * y + z * z), -s * z + c1 * x * y, s * y + c1 * x * z,
        s * z + c1 * x * y, 1 - c1 * (x * x + z * z), -s * x + c1 * y * z,
        -s * y + c1 * x * z, s * x + c1 * y * z, 1 - c1 * (x * x + y * y)];
      const p = par[j];
      const t = p < 0 ? [rj[0], rj[1], rj[2]] : [rj[3 * j] - rj[3 * p], rj[3 * j + 1] - rj[3 * p + 1], rj[3 * j + 2] - rj[3 * p + 2]];
      const o = 16 * j;
      if (p < 0) {
        for (let r = 0; r < 3; r++) { for (let c = 0; c < 3; c++) world[o + 4 * r + c] = R[3 * r + c]; world[o + 4 * r + 3] = t[r]; }
      } else {
        const q = 16 * p;
        for (let r = 0; r < 3; r++) {
          const a0 = world[q + 4 * r], a1 = world[q + 4 * r + 1], a2 = world[q + 4 * r + 2];
          for (let c = 0; c < 3; c++) world[o + 4 * r + c] = a0 * R[c] + a1 * R[3 + c] + a2 * R[6 + c];
          world[o + 4 * r + 3] = a0 * t[0] + a1 * t[1] + a2 * t[2] + world[q + 4 * r + 3];
        }
      }
      world[o + 12] = 0; world[o + 13] = 0; world[o + 14] = 0; world[o + 15] = 1;
      for (let r = 0; r < 3; r++) for (let c = 0; c < 4; c++) {
        let acc = 0;
        for (let k = 0; k < 4; k++) acc += world[o + 4 * r + k] * B[16 * j + 4 * k + c];
        S[12 * j + 4 * r + c] = acc;
      }
    }
  }

  // Pose one motion row: rotations (J*3), transl (3), expression (E). Fills this.pos / this.rot.
  skin(row) {
    const { A, S, pos, rot } = this, J = this.meta.joints, N = this.meta.num_free, E = this.meta.num_expression;
    this.kinematics(row);
    const tx = row[3 * J], ty = row[3 * J + 1], tz = row[3 * J + 2], expr = 3 * J + 3;
    // Free Gaussians: blend the top-K transforms, Shepperd's quaternion of the blended linear part.
    const K = A.freeK, fi = A.free_joint_indices, fw = A.free_joint_weights, fp = A.free_positions, fq = A.free_rotations;
    const q = this.q, L = this.L;
    for (let n = 0; n < N; n++) {
      blend(S, fi, fw, n * K, K, L);
      const l0 = L[0], l1 = L[1], l2 = L[2], l3 = L[3], l4 = L[4], l5 = L[5], l6 = L[6], l7 = L[7], l8 = L[8], l9 = L[9], l10 = L[10], l11 = L[11];
      const x = fp[3 * n], y = fp[3 * n + 1], z = fp[3 * n + 2], o = 4 * n;
      pos[o] = l0 * x + l1 * y + l2 * z + l3 + tx;
      pos[o + 1] = l4 * x + l5 * y + l6 * z + l7 + ty;
      pos[o + 2] = l8 * x + l9 * y + l10 * z + l11 + tz;
      quatFromMat(l0, l1, l2, l4, l5, l6, l8, l9, l10, q, 0);
      const bw = fq[o], bx = fq[o + 1], by = fq[o + 2], bz = fq[o + 3];
      rot[o] = q[0] * bw - q[1] * bx - q[2] * by - q[3] * bz;
      rot[o + 1] = q[0] * bx + q[1] * bw + q[2] * bz - q[3] * by;
      rot[o + 2] = q[0] * by - q[1] * bz + q[2] * bw + q[3] * bx;
      rot[o + 3] = q[0] * bz + q[1] * by - q[2] * bx + q[3] * bw;
    }
    // Part meshes: canonical + expression blend shapes, skinned with their exact weights (double).
    const V = A.numParts, v = this.verts, pp = A.part_points, dirs = A.part_exprdirs;
    for (let i = 0; i < 3 * V; i++) v[i] = pp[i];
    const Ed = A.part_exprdirs.length / (3 * V);
    for (let e = 0; e < Math.min(E, Ed); e++) {
      const c = row[expr + e];
      if (c === 0) continue;
      for (let i = 0, o = e * 3 * V; i < 3 * V; i++) v[i] += c * dirs[o + i];
    }
    const PK = A.partK, pi = A.part_joint_indices, pw = A.part_joint_weights, vp = this.vposed;
    for (let n = 0; n < V; n++) {
      blend(S, pi, pw, n * PK, PK, L);
      const l0 = L[0], l1 = L[1], l2 = L[2], l3 = L[3], l4 = L[4], l5 = L[5], l6 = L[6], l7 = L[7], l8 = L[8], l9 = L[9], l10 = L[10], l11 = L[11];
      const x = v[3 * n], y = v[3 * n + 1], z = v[3 * n + 2];
      const px = l0 * x + l1 * y + l2 * z + l3, py = l4 * x + l5 * y + l6 * z + l7, pz = l8 * x + l9 * y + l10 * z + l11;
      v[3 * n] = px; v[3 * n + 1] = py; v[3 * n + 2] = pz;
      vp[3 * n] = px; vp[3 * n + 1] = py; vp[3 * n + 2] = pz;
    }
    // One frame per used triangle: e1 along v0->v1, e3 the normal, e2 = e3 x e1.
    const tris = A.bound_triangles, qt = this.qtri;
    for (let t = 0; t < A.numTris; t++) {
      const a = 3 * tris[3 * t], b = 3 * tris[3 * t + 1], c = 3 * tris[3 * t + 2];
      const ax = v[b] - v[a], ay = v[b + 1] - v[a + 1], az = v[b + 2] - v[a + 2];
      const bx = v[c] - v[a], by = v[c + 1] - v[a + 1], bz = v[c + 2] - v[a + 2];
      const la = 1 / Math.max(Math.sqrt(ax * ax + ay * ay + az * az), 1e-20);
      const e1x = ax * la, e1y = ay * la, e1z = az * la;
      let nx = ay * bz - az * by, ny = az * bx - ax * bz, nz = ax * by - ay * bx;
      const ln = 1 / Math.max(Math.sqrt(nx * nx + ny * ny + nz * nz), 1e-20);
      nx *= ln; ny *= ln; nz *= ln;
      const e2x = ny * e1z - nz * e1y, e2y = nz * e1x - nx * e1z, e2z = nx * e1y - ny * e1x;
      quatFromMat(e1x, e2x, nx, e1y, e2y, ny, e1z, e2z, nz, qt, 4 * t);
    }
    const ti = A.bound_triangle_index, bary = A.bound_barycentrics, lr = A.bound_local_rotations, M = this.meta.num_bound;
    for (let m = 0; m < M; m++) {
      const t = ti[m], o = 4 * (N + m);
      const a = 3 * tris[3 * t], b = 3 * tris[3 * t + 1], c = 3 * tris[3 * t + 2];
      const w0 = bary[3 * m], w1 = bary[3 * m + 1], w2 = bary[3 * m + 2];
      pos[o] = tx + w0 * vp[a] + w1 * vp[b] + w2 * vp[c];
      pos[o + 1] = ty + w0 * vp[a + 1] + w1 * vp[b + 1] + w2 * vp[c + 1];
      pos[o + 2] = tz + w0 * vp[a + 2] + w1 * vp[b + 2] + w2 * vp[c + 2];
      const aw = qt[4 * t], ax = qt[4 * t + 1], ay = qt[4 * t + 2], az = qt[4 * t + 3];
      const bw = lr[4 * m], bx = lr[4 * m + 1], by = lr[4 * m + 2], bz = lr[4 * m + 3];
      rot[o] = aw * bw - ax * bx - ay * by - az * bz;
      rot[o + 1] = aw * bx + ax * bw + ay * bz - az * by;
      rot[o + 2] = aw * by - ax * bz + ay * bw + az * bx;
      rot[o + 3] = aw * bz + ax * by - ay * bx + az * bw;
    }
  }
}

// ------------------------------------------------------------------ depth sort

// Front-to-back order of the Gaussians in front of the near plane: an LSD radix sort (two 16-bit
// passes, stable) of the float32 camera depths' bit patterns, which order like the depths.
class Sorter {
  constructor(G) {
    this.keys = new Float32Array(G); this.bits = new Uint32Array(this.keys.buffer);
    this.a = new Uint32Array(G); this.b = new Uint32Array(G); this.count = new Uint32Array(65537);
    this.order = new Uint32Array(G);  // back to front, what the blending draws
  }
  sort(pos, view, opac) {
    const G = this.keys.length, keys = this.keys, bits = this.bits, v8 = view[8], v9 = view[9], v10 = view[10], v11 = view[11];
    let m = 0;
    const a = this.a, b = this.b, cnt = this.count;
    for (let g = 0; g < G; g++) {
      const z = v8 * pos[4 * g] + v9 * pos[4 * g + 1] + v10 * pos[4 * g + 2] + v11;
      if (z > NEAR && opac[g] >= ALPHA_MIN) { keys[g] = z; a[m++] = g; }
    }
    for (let shift = 0; shift < 32; shift += 16) {
      const src = shift ? b : a, dst = shift ? a : b;
      cnt.fill(0);
      for (let i = 0; i < m; i++) cnt[((bits[src[i]] >>> shift) & 0xffff) + 1]++;
      for (let i = 1; i <= 65536; i++) cnt[i] += cnt[i - 1];
      for (let i = 0; i < m; i++) { const g = src[i]; dst[cnt[(bits[g] >>> shift) & 0xffff]++] = g; }
    }
    const out = this.order;
    for (let i = 0; i < m; i++) out[i] = a[m - 1 - i];
    return m;
  }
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
  const { meta, A, motions } = await loadAvatar();
  const G = meta.num_free + meta.num_bound;
  const skinner = new Skinner(meta, A), sorter = new Sorter(G), gl = new Splatter(canvas, G, skinner.rows);
  // Static per-Gaussian data: linear scales + opacity, RGB (degree 0: the same from every side).
  const shape = new Float32Array(skinner.rows * TEX_W * 4), color = new Float32Array(skinner.rows * TEX_W * 4);
  const opac = new Float32Array(G);
  [["free", 0], ["bound", meta.num_free]].forEach(([pre, off]) => {
    const s = A[pre + "_scales"], o = A[pre + "_opacities"], c = A[pre + "_sh_dc"];
    for (let i = 0; i < o.length; i++) {
      const g = 4 * (off + i);
      shape[g] = s[3 * i]; shape[g + 1] = s[3 * i + 1]; shape[g + 2] = s[3 * i + 2]; shape[g + 3] = o[i];
      for (let k = 0; k < 3; k++) color[g + k] = Math.max(0, 0.5 + SH_C0 * c[3 * i + k]);
      opac[off + i] = o[i];
    }
  });
  gl.upload("uShape", shape); gl.upload("uColor", color);

  const [lo, hi] = meta.bounds, fovy = 30;
  const target = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])];
  const orbit = { radius: 0.6 * (hi[1] - lo[1]) / Math.tan(fovy * Math.PI / 360) + 0.5, azimuth: 0, elevation: 90 };
  const state = { motion: 0, frame: 0, playing: true, fixed: null, bg: [1, 1, 1], posedKey: null, t0: performance.now(), f0: 0 };
  const stats = { fps: 0, skin_ms: 0, sort_ms: 0, draw_ms: 0, gaussians: G };

  function camera() {
    if (state.fixed) return state.fixed;
    const w = Math.max(1, Math.round(canvas.clientWidth)), h = Math.max(1, Math.round(canvas.clientHeight));
    const th = orbit.elevation * Math.PI / 180, ph = orbit.azimuth * Math.PI / 180, r = orbit.radius;
    const eye = [target[0] + r * Math.sin(th) * Math.sin(ph), target[1] + r * Math.cos(th), target[2] + r * Math.sin(th) * Math.cos(ph)];
    const f = 0.5 * h / Math.tan(fovy * Math.PI / 360);
    return { view: lookAt(eye, target), K: [f, 0, 0.5 * w, 0, f, 0.5 * h, 0, 0, 1], width: w, height: h };
  }

  function render(sync) {
    const m = motions[state.motion], cam = camera();
    const k = Math.min(state.frame, m.frames - 1);
    const t0 = performance.now();
    if (state.posedKey !== `${state.motion}:${k}`) {
      skinner.skin(m.rows.subarray(k * m.columns, (k + 1) * m.columns));
      gl.upload("uPos", skinner.pos); gl.upload("uRot", skinner.rot);
      state.posedKey = `${state.motion}:${k}`;
    }
    const t1 = performance.now();
    const count = sorter.sort(skinner.pos, cam.view, opac);
    const t2 = performance.now();
    gl.draw(sorter.order, count, cam.view, cam.K, cam.width, cam.height, state.bg);
    if (sync) gl.gl.readPixels(0, 0, 1, 1, gl.gl.RGBA, gl.gl.UNSIGNED_BYTE, new Uint8Array(4));  // wait for the GPU
    const t3 = performance.now();
    const e = 0.1;
    stats.skin_ms += e * (t1 - t0 - stats.skin_ms); stats.sort_ms += e * (t2 - t1 - stats.sort_ms); stats.draw_ms += e * (t3 - t2 - stats.draw_ms);
    return [t1 - t0, t2 - t1, t3 - t2];
  }

  // Controls
  const $ = (id) => document.getElementById(id);
  const playBtn = $("play"), timeline = $("timeline"), picker = $("motion"), fpsLabel = $("fps");
  motions.forEach((m, i) => { const o = document.createElement("option"); o.value = i; o.textContent = `${m.name} (${m.frames} frames)`; picker.appendChild(o); });
  function setMotion(i) { state.motion = i; state.frame = 0; timeline.max = motions[i].frames - 1; picker.value = i; state.t0 = performance.now(); state.f0 = 0; }
  setMotion(0);
  playBtn.onclick = () => { state.playing = !state.playing; playBtn.textContent = state.playing ? "Pause" : "Play"; state.t0 = performance.now(); state.f0 = state.frame; };
  timeline.oninput = () => { state.frame = +timeline.value; state.playing = false; playBtn.textContent = "Play"; };
  picker.onchange = () => setMotion(+picker.value);
  $("background").oninput = (e) => { const v = e.target.value; state.bg = [1, 3, 5].map((i) => parseInt(v.slice(i, i + 2), 16) / 255); };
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

  let frames = 0, tFps = performance.now();
  function tick(now) {
    const m = motions[state.motion];
    if (state.playing) {
      state.frame = (state.f0 + Math.floor((now - state.t0) * meta.fps / 1000)) % m.frames;
      timeline.value = state.frame;
    }
    render(false);
    frames++;
    if (now - tFps > 1000) {
      stats.fps = 1000 * frames / (now - tFps); frames = 0; tFps = now;
      fpsLabel.textContent = `${stats.fps.toFixed(1)} fps · skin ${stats.skin_ms.toFixed(1)} · sort ${stats.sort_ms.toFixed(1)} · submit ${stats.draw_ms.toFixed(1)} ms · ${G} splats`;
    }
    requestAnimationFrame(tick);
  }
  requestAnimationFrame(tick);

  Object.assign(window.dwg, {
    meta, stats, orbit, motions: motions.map((m) => ({ name: m.name, frames: m.frames })),
    setFrame(k) { state.playing = false; playBtn.textContent = "Play"; state.frame = k; timeline.value = k; render(true); },
    setMotion(i) { setMotion(i); render(true); },
    setCamera(view, K, width, height) { state.fixed = { view: Float64Array.from(view), K: Array.from(K), width, height };
      Object.assign(canvas.style, { flex: "none", width: width + "px", height: height + "px" }); render(true); },
    setBackground(rgb) { state.bg = Array.from(rgb); render(true); },
    play() { if (!state.playing) playBtn.onclick(); },
    capture() { render(true); return canvas.toDataURL("image/png"); },
    bench(n) { const acc = [0, 0, 0]; for (let i = 0; i < n; i++) { state.posedKey = null; state.frame = (state.frame + 1) % motions[state.motion].frames;
      render(true).forEach((t, j) => { acc[j] += t / n; }); } return { skin_ms: acc[0], sort_ms: acc[1], draw_ms: acc[2] }; },
  });
}

window.dwg = { errors };
window.dwg.ready = main().then(() => true, (e) => { errors.push(String(e && e.message || e)); console.error(e); document.getElementById("fps").textContent = String(e && e.message || e); throw e; });
})();
