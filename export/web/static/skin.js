// dwg web player, the per-frame work that is not drawing: skinning (the skinning graph's maths),
// view-dependent colour (real SH of degree 0-3), the depth sort and, when the folder carries it,
// the avatar's NRDeform graph through onnxruntime-web. Runs in a Web Worker (worker.js) or, with
// ?worker=0, on the page's thread (player.js); both call Engine.frame. No third-party code.
"use strict";
const NEAR = 0.2, ALPHA_MIN = 1 / 255;
const TEX_W = 4096;  // texels per row of the per-Gaussian textures
// Real SH constants, Inria's basis order and signs (dwg.runtime.splat._conventions).
const SH_C0 = 0.28209479177387814, SH_C1 = 0.4886025119029199;
const SH_C2 = [1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396];
const SH_C3 = [-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
  1.445305721320277, -0.5900435899266435];

// ------------------------------------------------------------------ arrays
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

  // Pose one motion row: rotations (J*3), transl (3), expression (E), with the free Gaussians at
  // fp (N*3) turned by fq (N*4, wxyz): canonical, or after NRDeform. Fills this.pos / this.rot.
  skin(row, fp, fq) {
    const { A, S, pos, rot } = this, J = this.meta.joints, N = this.meta.num_free, E = this.meta.num_expression;
    this.kinematics(row);
    const tx = row[3 * J], ty = row[3 * J + 1], tz = row[3 * J + 2], expr = 3 * J + 3;
    // Free Gaussians: blend the top-K transforms, Shepperd's quaternion of the blended linear part.
    const K = A.freeK, fi = A.free_joint_indices, fw = A.free_joint_weights;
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

// ------------------------------------------------------------------ view-dependent colour

// RGB = max(0, 0.5 + sum_k sh[g, k] Y_k(d)) at d the unit vector from the camera centre to the
// posed Gaussian (dwg.runtime.splat's eval_sh), for G Gaussians with C coefficients each.
function shColors(sh, C, pos, eye, G, out) {
  const ex = eye[0], ey = eye[1], ez = eye[2];
  for (let g = 0; g < G; g++) {
    let x = pos[4 * g] - ex, y = pos[4 * g + 1] - ey, z = pos[4 * g + 2] - ez;
    const n = 1 / Math.max(Math.sqrt(x * x + y * y + z * z), 1e-12);
    x *= n; y *= n; z *= n;
    const o = 3 * C * g, w = 4 * g;
    for (let c = 0; c < 3; c++) {
      const k = o + c;
      let v = SH_C0 * sh[k];
      if (C > 1) {
        v += -SH_C1 * y * sh[k + 3] + SH_C1 * z * sh[k + 6] - SH_C1 * x * sh[k + 9];
        if (C > 4) {
          const xx = x * x, yy = y * y, zz = z * z;
          v += SH_C2[0] * x * y * sh[k + 12] + SH_C2[1] * y * z * sh[k + 15] + SH_C2[2] * (2 * zz - xx - yy) * sh[k + 18]
            + SH_C2[3] * x * z * sh[k + 21] + SH_C2[4] * (xx - yy) * sh[k + 24];
          if (C > 9) {
            v += SH_C3[0] * y * (3 * xx - yy) * sh[k + 27] + SH_C3[1] * x * y * z * sh[k + 30]
              + SH_C3[2] * y * (4 * zz - xx - yy) * sh[k + 33] + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[k + 36]
              + SH_C3[4] * x * (4 * zz - xx - yy) * sh[k + 39] + SH_C3[5] * z * (xx - yy) * sh[k + 42]
              + SH_C3[6] * x * (xx - 3 * yy) * sh[k + 45];
          }
        }
      }
      out[w + c] = Math.max(0, 0.5 + v);
    }
  }
}

// ------------------------------------------------------------------ one frame

// Camera centre -R^T t of a row-major 4x4 world-to-camera matrix.
function cameraCentre(V) {
  const t = [V[3], V[7], V[11]];
  return [0, 1, 2].map((c) => -(V[c] * t[0] + V[4 + c] * t[1] + V[8 + c] * t[2]));
}

class Engine {
  // meta: avatar.json; buf: avatar.bin; motions: [{frames, columns, rows (Float32Array)}];
  // deform: null, or async (positions N*3, bodyPose 63) -> {position_offsets, scale_offsets, rotation_offsets}.
  constructor(meta, buf, motions, deform) {
    const A = {};
    for (const [name, spec] of Object.entries(meta.arrays)) A[name] = view(buf, spec);
    A.freeK = meta.arrays.free_joint_indices.shape[1];
    A.partK = meta.arrays.part_joint_indices.shape[1];
    A.numParts = meta.arrays.part_points.shape[0];
    A.numTris = meta.arrays.bound_triangles.shape[0];
    this.meta = meta; this.A = A; this.motions = motions; this.deform = deform || null; this.useDeform = false;
    this.skinner = new Skinner(meta, A);
    const G = this.skinner.G, rows = this.skinner.rows, N = meta.num_free;
    this.G = G; this.sorter = new Sorter(G);
    this.C = (meta.sh_degree + 1) ** 2;
    this.sh = new Float32Array(G * 3 * this.C);
    this.sh.set(A.free_sh); this.sh.set(A.bound_sh, 3 * this.C * N);
    // Linear scales + opacity per Gaussian; the free ones change under NRDeform.
    this.shape = new Float32Array(rows * TEX_W * 4); this.opac = new Float32Array(G);
    [["free", 0], ["bound", N]].forEach(([pre, off]) => {
      const s = A[pre + "_scales"], o = A[pre + "_opacities"];
      for (let i = 0; i < o.length; i++) {
        const g = 4 * (off + i);
        this.shape[g] = s[3 * i]; this.shape[g + 1] = s[3 * i + 1]; this.shape[g + 2] = s[3 * i + 2]; this.shape[g + 3] = o[i];
        this.opac[off + i] = o[i];
      }
    });
    this.color = new Float32Array(rows * TEX_W * 4);
    if (this.C === 1) shColors(this.sh, 1, this.skinner.pos, [0, 0, 0], G, this.color);  // the same from every side
    this.fp = new Float32Array(3 * N); this.fq = new Float32Array(4 * N);
    this.posedKey = null; this.colorKey = null;
  }

  // Pose, colour and sort frame `frame` of motion `motion` for the row-major world-to-camera `view`
  // (16). Returns the arrays to upload (pos, rot always; color when it changed; shape when NRDeform
  // changed it), the draw order and count, and the stage times in ms.
  async frame(motion, frame, view, fresh) {
    const m = this.motions[motion], k = Math.min(frame, m.frames - 1), A = this.A, N = this.meta.num_free;
    const out = { skin_ms: 0, deform_ms: 0, sh_ms: 0, sort_ms: 0 };
    const key = `${motion}:${k}:${this.useDeform}`;
    let t = performance.now();
    if (fresh || key !== this.posedKey) {
      const row = m.rows.subarray(k * m.columns, (k + 1) * m.columns);
      let fp = A.free_positions, fq = A.free_rotations;
      if (this.useDeform && this.deform) {
        const J = this.meta.joints, d = await this.deform(A.free_positions, row.subarray(3, 66));
        const dp = d.position_offsets, ds = d.scale_offsets, dq = d.rotation_offsets, fs = A.free_scales, sh = this.shape;
        fp = this.fp; fq = this.fq;
        for (let i = 0; i < 3 * N; i++) fp[i] = A.free_positions[i] + dp[i];
        for (let n = 0; n < N; n++) {
          let w = A.free_rotations[4 * n] + dq[4 * n], x = A.free_rotations[4 * n + 1] + dq[4 * n + 1];
          let y = A.free_rotations[4 * n + 2] + dq[4 * n + 2], z = A.free_rotations[4 * n + 3] + dq[4 * n + 3];
          const r = 1 / Math.max(Math.sqrt(w * w + x * x + y * y + z * z), 1e-20);
          fq[4 * n] = w * r; fq[4 * n + 1] = x * r; fq[4 * n + 2] = y * r; fq[4 * n + 3] = z * r;
          for (let c = 0; c < 3; c++) sh[4 * n + c] = Math.max(0, fs[3 * n + c] + ds[3 * n + c]);
        }
        out.shape = this.shape;
        this.shapeDirty = true;
        const t1 = performance.now(); out.deform_ms = t1 - t; t = t1;
      } else if (this.shapeDirty) {
        const fs = A.free_scales, sh = this.shape;
        for (let n = 0; n < N; n++) for (let c = 0; c < 3; c++) sh[4 * n + c] = fs[3 * n + c];
        out.shape = this.shape; this.shapeDirty = false;
      }
      this.skinner.skin(row, fp, fq);
      this.posedKey = key; this.colorKey = null;
      out.pos = this.skinner.pos; out.rot = this.skinner.rot;
      const t1 = performance.now(); out.skin_ms = t1 - t; t = t1;
    }
    if (this.C > 1) {
      const eye = cameraCentre(view), ck = `${this.posedKey}:${eye}`;
      if (ck !== this.colorKey) {
        shColors(this.sh, this.C, this.skinner.pos, eye, this.G, this.color);
        this.colorKey = ck; out.color = this.color;
      }
      const t1 = performance.now(); out.sh_ms = t1 - t; t = t1;
    }
    out.count = this.sorter.sort(this.skinner.pos, view, this.opac);
    out.order = this.sorter.order;
    out.sort_ms = performance.now() - t;
    return out;
  }
}

// The avatar's NRDeform graph (nrdeform.onnx, written beside avatar.json with --nrdeform) run by
// onnxruntime-web's WASM backend (vendor/, copied from the npm package by dwg.export.web.vendor):
// an async (positions N*3, bodyPose 63) -> offsets function. In a worker ort is loaded here; on
// the page's thread player.js loads it with a script element first.
async function makeDeform(meta) {
  if (typeof ort === "undefined") importScripts("vendor/ort.wasm.min.js");
  ort.env.wasm.numThreads = 1;  // threads need a cross-origin-isolated page, which a static folder is not
  ort.env.wasm.wasmPaths = new URL("vendor/", self.location.href).href;
  const session = await ort.InferenceSession.create(new URL("nrdeform.onnx", self.location.href).href,
    { executionProviders: ["wasm"] });
  const N = meta.num_free, pose = new Float32Array(63);
  return async (positions, bodyPose) => {
    pose.set(bodyPose);
    // A template avatar (no field graph, the only kind the page deforms) takes its canonical
    // positions as deform_features (dwg.runtime.graphs).
    const r = await session.run({ deform_features: new ort.Tensor("float32", positions.slice(), [N, 3]),
      body_pose: new ort.Tensor("float32", pose, [1, 63]) });
    return { position_offsets: r.position_offsets.data, scale_offsets: r.scale_offsets.data,
      rotation_offsets: r.rotation_offsets.data };
  };
}
