// Reference vectors for tests/test_meshopt_decode.py: streams encoded and decoded by the npm
// `meshoptimizer` package (the reference library's WebAssembly build), for every mode, both
// attribute versions and every filter, including those the compressed corpus lacks (INDICES,
// COLOR, version-1 channel modes on varied data).
// usage: node scripts/meshopt_vectors.mjs MESHOPTIMIZER_DIR OUT_DIR
// writes OUT_DIR/vectors.json (one entry per case: mode, filter, count, stride, the byte range
// of the compressed stream in vectors.bin and the SHA-256 of its reference decode) and
// vectors.bin.
import crypto from 'crypto';
import fs from 'fs';
import path from 'path';
import { pathToFileURL } from 'url';

const dir = process.argv[2];
const out = process.argv[3];
const { MeshoptEncoder } = await import(pathToFileURL(path.join(dir, 'meshopt_encoder.js')));
const { MeshoptDecoder } = await import(pathToFileURL(path.join(dir, 'meshopt_decoder.mjs')));
await MeshoptEncoder.ready;
await MeshoptDecoder.ready;

let seed = 12345;
const rand = () => ((seed = (Math.imul(seed, 1103515245) + 12345) >>> 0) / 4294967296);

const cases = [];
const chunks = [];
let offset = 0;
function put(bytes) {
  const start = offset;
  chunks.push(Buffer.from(bytes.buffer, bytes.byteOffset, bytes.byteLength));
  offset += bytes.byteLength;
  return [start, bytes.byteLength];
}
function add(name, raw, count, stride, mode, filter, version) {
  const encoded = MeshoptEncoder.encodeGltfBuffer(raw, count, stride, mode, version);
  const decoded = new Uint8Array(count * stride);
  MeshoptDecoder.decodeGltfBuffer(decoded, count, stride, encoded, mode, filter);
  cases.push({ name, mode, filter, count, stride, version, encoded: put(encoded),
    sha256: crypto.createHash('sha256').update(decoded).digest('hex') });
}

// ATTRIBUTES: smooth, noisy, constant and random bytes; 16-bit ramps; floats (XOR channels).
for (const version of [0, 1]) {
  for (const stride of [4, 8, 12, 16, 32, 64]) {
    for (const count of [1, 15, 17, 270]) {
      const raw = new Uint8Array(count * stride);
      const kind = (stride + count + version) % 4;
      for (let i = 0; i < count; i++) {
        for (let k = 0; k < stride; k++) {
          const v = kind === 0 ? i * (k + 1) + (rand() < 0.1 ? rand() * 9 : 0)
            : kind === 1 ? rand() * 256 : kind === 2 ? (k % 3 === 0 ? 7 : i >> 3) : (i * 37 + k * 11) ^ (i >> 2);
          raw[i * stride + k] = v & 255;
        }
      }
      add(`attr v${version} s${stride} n${count} k${kind}`, raw, count, stride, 'ATTRIBUTES', 'NONE', version);
    }
    const n = 160;
    const f = new Float32Array(n * stride / 4);
    for (let i = 0; i < f.length; i++) f[i] = Math.sin(i * 0.01) * 100 + (i % (stride / 4)) * 3.5;
    add(`attr float v${version} s${stride}`, new Uint8Array(f.buffer), n, stride, 'ATTRIBUTES', 'NONE', version);
    const h = new Uint16Array(n * stride / 2);
    for (let i = 0; i < h.length; i++) h[i] = (i * 977 + (i >> 4) * 13) & 0xffff;
    add(`attr u16 v${version} s${stride}`, new Uint8Array(h.buffer), n, stride, 'ATTRIBUTES', 'NONE', version);
  }
}

// TRIANGLES: a vertex-cache-friendly grid, shuffled triangles, large indices; INDICES: strips.
function grid(w, h) {
  const idx = [];
  for (let y = 0; y < h; y++) for (let x = 0; x < w; x++) {
    const a = y * (w + 1) + x, b = a + 1, c = a + w + 1, d = c + 1;
    idx.push(a, c, b, b, c, d);
  }
  return idx;
}
const tri = {
  grid: grid(20, 20),
  shuffled: (() => { const g = grid(12, 9); const t = []; for (let i = 0; i < g.length; i += 3) t.push(g.slice(i, i + 3)); t.sort(() => rand() - 0.5); return t.flat(); })(),
  far: (() => { const t = []; for (let i = 0; i < 300; i++) t.push(70000 + i * 7, (rand() * 90000) | 0, 65000 + i); return t; })(),
};
for (const [name, list] of Object.entries(tri)) {
  for (const stride of [2, 4]) {
    if (stride === 2 && Math.max(...list) > 65535) continue;
    const arr = stride === 2 ? new Uint16Array(list) : new Uint32Array(list);
    add(`triangles ${name} s${stride}`, new Uint8Array(arr.buffer), list.length, stride, 'TRIANGLES', 'NONE');
  }
}
const seqs = {
  strip: Array.from({ length: 500 }, (_, i) => (i >> 1) + (i & 1) * 1000),
  random: Array.from({ length: 400 }, () => (rand() * 60000) | 0),
  lines: Array.from({ length: 600 }, (_, i) => i - (i >> 1)),
};
for (const [name, list] of Object.entries(seqs)) {
  for (const stride of [2, 4]) {
    const arr = stride === 2 ? new Uint16Array(list) : new Uint32Array(list);
    add(`indices ${name} s${stride}`, new Uint8Array(arr.buffer), list.length, stride, 'INDICES', 'NONE');
  }
}

// Filters: unit vectors, quaternions, floats over a wide range, colours.
function unitVectors(n) {
  const v = new Float32Array(n * 4);
  for (let i = 0; i < n; i++) {
    let x = rand() * 2 - 1, y = rand() * 2 - 1, z = rand() * 2 - 1;
    if (i % 17 === 0) { x = i % 2 ? 1 : -1; y = 0; z = 0; }
    const l = Math.hypot(x, y, z) || 1;
    v.set([x / l, y / l, z / l, i % 2 ? 1 : -1], i * 4);
  }
  return v;
}
for (const stride of [4, 8]) {
  for (const bits of stride === 4 ? [4, 8] : [8, 12, 16]) {
    const n = 200;
    const enc = MeshoptEncoder.encodeFilterOct(unitVectors(n), n, stride, bits);
    for (const version of [0, 1]) add(`oct s${stride} b${bits} v${version}`, enc, n, stride, 'ATTRIBUTES', 'OCTAHEDRAL', version);
  }
}
for (const bits of [4, 9, 12, 16]) {
  const n = 200;
  const q = unitVectors(n);
  for (let i = 0; i < n; i++) {
    const w = rand() * 2 - 1, s = Math.sqrt(1 - w * w);
    q.set([q[i * 4] * s, q[i * 4 + 1] * s, q[i * 4 + 2] * s, w], i * 4);
  }
  add(`quat b${bits}`, MeshoptEncoder.encodeFilterQuat(q, n, 8, bits), n, 8, 'ATTRIBUTES', 'QUATERNION', 1);
}
for (const mode of ['Separate', 'SharedVector', 'SharedComponent', 'Clamped']) {
  for (const stride of [4, 12, 16]) {
    const n = 150;
    const f = new Float32Array(n * stride / 4);
    for (let i = 0; i < f.length; i++) f[i] = (rand() - 0.5) * Math.pow(2, (i % 40) - 20) + (i % 7 === 0 ? 0 : 1e-3);
    add(`exp ${mode} s${stride}`, MeshoptEncoder.encodeFilterExp(f, n, stride, 15, mode), n, stride, 'ATTRIBUTES', 'EXPONENTIAL', 1);
  }
}
for (const stride of [4, 8]) {
  for (const bits of stride === 4 ? [3, 6, 8] : [8, 10, 12, 16]) {
    const n = 200;
    const c = new Float32Array(n * 4);
    for (let i = 0; i < c.length; i++) c[i] = i % 97 === 0 ? (i % 2) : rand();
    add(`color s${stride} b${bits}`, MeshoptEncoder.encodeFilterColor(c, n, stride, bits), n, stride, 'ATTRIBUTES', 'COLOR', 1);
  }
}

fs.mkdirSync(out, { recursive: true });
fs.writeFileSync(path.join(out, 'vectors.bin'), Buffer.concat(chunks));
fs.writeFileSync(path.join(out, 'vectors.json'), JSON.stringify({ source: 'npm meshoptimizer ' + JSON.parse(fs.readFileSync(path.join(dir, 'package.json'))).version, cases }, null, 0) + '\n');
console.log(cases.length, 'cases,', offset, 'bytes');
