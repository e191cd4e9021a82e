// BANet depth in the browser: LiteRT.js runs an export's .tflite files on WebAssembly (XNNPACK) or WebGPU.
//
// The image is fitted to the model's input and the depth mapped back as banet_tf.runtime.imaging does for
// deploy/infer_tflite.py: OpenCV's INTER_AREA (or INTER_LINEAR when enlarging) into the top-left corner of
// a zero input, then the padding cropped off and the depth resized bilinearly to the image. OpenCV.js gives
// the first bit for bit; the second is computed here in double precision, as OpenCV does for float maps.
// The model's description is its `banet_tf` metadata, read from the flatbuffer as the Python runtime reads it.
//
// `window.banet` is the page's programmatic face, for tests and benchmarks/web.py: the same functions the
// controls call.

import {isWebGPUSupported, loadAndCompile, loadLiteRt, Tensor, unloadLiteRt} from '@litertjs/core';

const WASM_DIR = '/vendor/litertjs-core/wasm/';
const METADATA_NAME = 'banet_tf';
const TIMING_RUNS = 3;
// TFLite's TensorType enum: the types a BANet input or output can have.
const TENSOR_TYPES = {0: 'float32', 1: 'float16', 2: 'int32', 3: 'uint8', 7: 'int16', 9: 'int8'};
const TYPED = {float32: Float32Array, uint8: Uint8Array, int8: Int8Array, int16: Int16Array, int32: Int32Array};

/** An error whose message is for the user: shown on the page as it is. */
class PageError extends Error {}

// ---------------------------------------------------------------------------------------------------------
// The .tflite flatbuffer: just what the page needs of LiteRT's schema (Model, SubGraph, Tensor, Buffer,
// Metadata, QuantizationParameters), read field by field through their vtables.

class Table {
  constructor(view, pos) {
    this.view = view;
    this.pos = pos;
    this.vtable = pos - view.getInt32(pos, true);
    this.vtableSize = view.getUint16(this.vtable, true);
  }
  offset(field) {
    const at = 4 + 2 * field;
    return at < this.vtableSize ? this.view.getUint16(this.vtable + at, true) : 0;
  }
  uint32(field, fallback = 0) {
    const o = this.offset(field);
    return o ? this.view.getUint32(this.pos + o, true) : fallback;
  }
  int8(field, fallback = 0) {
    const o = this.offset(field);
    return o ? this.view.getInt8(this.pos + o) : fallback;
  }
  table(field) {  // a table field, or null
    const o = this.offset(field);
    if (!o) return null;
    const at = this.pos + o;
    return new Table(this.view, at + this.view.getUint32(at, true));
  }
  vector(field) {  // [start, length] of a vector field, or null
    const o = this.offset(field);
    if (!o) return null;
    const at = this.pos + o;
    const start = at + this.view.getUint32(at, true);
    return [start + 4, this.view.getUint32(start, true)];
  }
  tables(field) {
    const v = this.vector(field);
    if (!v) return [];
    const [start, length] = v;
    return Array.from({length}, (_, i) => {
      const at = start + 4 * i;
      return new Table(this.view, at + this.view.getUint32(at, true));
    });
  }
  bytes(field) {
    const v = this.vector(field);
    return v ? new Uint8Array(this.view.buffer, this.view.byteOffset + v[0], v[1]) : null;
  }
  string(field) {
    const b = this.bytes(field);
    return b ? new TextDecoder().decode(b) : '';
  }
  numbers(field, size, read) {
    const v = this.vector(field);
    return v ? Array.from({length: v[1]}, (_, i) => read(v[0] + size * i)) : [];
  }
}

function tensorInfo(tensor) {
  const view = tensor.view;
  const type = tensor.int8(1);
  const quant = tensor.table(4);
  const scale = quant ? quant.numbers(2, 4, (at) => view.getFloat32(at, true)) : [];
  const zeroPoint = quant ? quant.numbers(3, 8, (at) => Number(view.getBigInt64(at, true))) : [];
  return {
    shape: tensor.numbers(0, 4, (at) => view.getInt32(at, true)),
    dtype: TENSOR_TYPES[type] ?? `type ${type}`,
    scale: scale.length ? scale[0] : 0,
    zeroPoint: zeroPoint.length ? zeroPoint[0] : 0,
  };
}

// The digest its export records (banet_tf.runtime.metadata): SHA-256 of the file, its own 64 digits read as zeros.
const DIGEST_PREFIX = new TextEncoder().encode('"content_sha256": "');
const DIGEST_MISMATCH = 'its content does not match the digest its export recorded (the file is damaged or was changed)';

/** Where `pattern` first occurs in `bytes` at or after `from`, or -1. */
function findBytes(bytes, pattern, from = 0) {
  for (let at = bytes.indexOf(pattern[0], from); at >= 0; at = bytes.indexOf(pattern[0], at + 1)) {
    let i = 1;
    while (i < pattern.length && bytes[at + i] === pattern[i]) i += 1;
    if (i === pattern.length) return at;
  }
  return -1;
}

function hex(buffer) {
  return [...new Uint8Array(buffer)].map((b) => b.toString(16).padStart(2, '0')).join('');
}

/**
 * `readModel`, the file's recorded digest checked first, as the Python runtime checks it before LiteRT sees the
 * bytes: `digest` is 'holds', or 'none recorded' for a model converted elsewhere (no banet_tf entry). A file that
 * does not match, or whose banet_tf entry has lost its digest, is a PageError naming `source`.
 */
export async function checkedModel(bytes, source) {
  const found = findBytes(bytes, DIGEST_PREFIX);  // the first: the entry lies in the file's first kilobytes
  if (found >= 0) {
    const start = found + DIGEST_PREFIX.length;
    const recorded = new TextDecoder().decode(bytes.subarray(start, start + 64));
    const zeroed = bytes.slice();
    zeroed.fill(48, start, start + 64);  // '0'
    if (hex(await crypto.subtle.digest('SHA-256', zeroed)) !== recorded) {
      throw new PageError(`${source}: ${DIGEST_MISMATCH}`);
    }
  }
  const info = readModel(bytes, source);
  if (found < 0 && info.description !== null) {
    throw new PageError(`${source}: its ${METADATA_NAME} metadata records no content_sha256, so ${DIGEST_MISMATCH}`);
  }
  return {...info, digest: found >= 0 ? 'holds' : 'none recorded'};
}

/**
 * What a .tflite says of itself: its banet_tf description (null when it has none), its one input and
 * output, and its operator count. Throws a PageError naming `source` for anything else.
 */
export function readModel(bytes, source) {
  if (bytes.length < 8 || new TextDecoder().decode(bytes.subarray(4, 8)) !== 'TFL3') {
    throw new PageError(`${source} is not a .tflite model (no TFL3 flatbuffer identifier)`);
  }
  let model, graph, inputs, outputs, description = null;
  try {
    const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    model = new Table(view, view.getUint32(0, true));
    [graph] = model.tables(2);
    const tensors = graph.tables(0);
    inputs = graph.numbers(1, 4, (at) => view.getInt32(at, true)).map((i) => tensorInfo(tensors[i]));
    outputs = graph.numbers(2, 4, (at) => view.getInt32(at, true)).map((i) => tensorInfo(tensors[i]));
    const buffers = model.tables(4);
    for (const entry of model.tables(6)) {
      if (entry.string(0) !== METADATA_NAME) continue;
      const data = buffers[entry.uint32(1)]?.bytes(0);
      if (!data || !data.length) throw new PageError(`${source}: its ${METADATA_NAME} metadata is empty`);
      description = JSON.parse(new TextDecoder('utf-8', {fatal: true}).decode(data));
      if (typeof description !== 'object' || description === null || Array.isArray(description)) {
        throw new PageError(`${source}: its ${METADATA_NAME} metadata is not a JSON object`);
      }
    }
  } catch (error) {
    if (error instanceof PageError) throw error;
    throw new PageError(`${source}: not a readable .tflite flatbuffer (cut short or corrupt): ${error.message}`);
  }
  const ops = graph.vector(3)?.[1] ?? 0;
  if (inputs.length !== 1 || outputs.length !== 1) {
    throw new PageError(`${source} is not a BANet depth model: it has ${inputs.length} input(s) and ` +
      `${outputs.length} output(s), not one image and one depth map`);
  }
  const [input, output] = [inputs[0], outputs[0]];
  const [n, h, w, c] = input.shape;
  if (input.shape.length !== 4 || n !== 1 || c !== 3 || !['float32', 'uint8', 'int8'].includes(input.dtype)) {
    throw new PageError(`${source} is not a BANet depth model: its input is ${input.shape.join('x')} ` +
      `${input.dtype}, not one (1, H, W, 3) RGB image`);
  }
  const outputSize = output.shape.reduce((a, b) => a * b, 1);
  if (outputSize !== h * w || !TYPED[output.dtype]) {
    throw new PageError(`${source} is not a BANet depth model: its output is ${output.shape.join('x')} ` +
      `${output.dtype}, not one ${h}x${w} depth map`);
  }
  return {description, input, output, inputSize: [h, w], ops};
}

/** The one line the Python runtime prints of a description (banet_tf.runtime.metadata.summary). */
export function summary(description) {
  if (!description) {
    return 'no banet_tf metadata (converted elsewhere?): assuming RGB in [0, 255] and depth in metres';
  }
  const size = (description.input?.size ?? []).join('x') || '?';
  const focal = description.training?.focal_px;
  const output = description.output ?? {};
  const scale = output.depth_scale;
  return `BANet-${description.variant ?? '?'} (${description.backbone ?? '?'}), ${description.format ?? '?'}, ` +
    `${size} input, depth in ${output.units ?? '?'} up to ${output.max_depth}` +
    (typeof scale === 'number' ? ` (x${scale.toFixed(4)} to match float32)` : '') +
    (typeof focal === 'number' ? `, trained at focal ${focal.toFixed(1)} px` : '') +
    `, banet-tf ${description.version ?? '?'}`;
}

// ---------------------------------------------------------------------------------------------------------
// Fitting an image to the input and mapping the depth back (banet_tf.runtime.imaging).

let cvReady = null;

/** OpenCV.js, once its WebAssembly has started. */
function opencv() {
  cvReady ??= new Promise((resolve, reject) => {
    const started = Date.now();
    const poll = () => {
      const cv = globalThis.cv;
      if (cv && cv.Mat) return resolve();
      if (cv && !cv.Mat && !cv.__banetHooked) {
        cv.__banetHooked = true;
        const previous = cv.onRuntimeInitialized;
        cv.onRuntimeInitialized = () => { previous?.(); resolve(); };
      }
      if (Date.now() - started > 60000) return reject(new PageError('OpenCV.js did not start within 60 s'));
      setTimeout(poll, 20);
    };
    poll();
  });
  return cvReady;  // resolves with nothing: the emscripten module is thenable and must not be awaited itself
}

/** Python's round(): halves to even. */
function roundHalfEven(x) {
  const r = Math.round(x);
  return Math.abs(x % 1) === 0.5 && r % 2 !== 0 ? r - 1 : r;
}

/**
 * `fit_to_input`: (h, w, 3) uint8 RGB to the model's (H, W, 3) float32 input in [0, 255], and the placement
 * `{imageSize, validSize}` that `restoreToImage` needs.
 */
export function fitToInput(rgb, h, w, inputSize) {
  const cv = globalThis.cv;
  const [inH, inW] = inputSize;
  const scale = Math.min(inH / h, inW / w);
  const valid = [Math.max(1, Math.min(inH, roundHalfEven(h * scale))),
    Math.max(1, Math.min(inW, roundHalfEven(w * scale)))];
  const src = cv.matFromArray(h, w, cv.CV_8UC3, rgb);
  const dst = new cv.Mat();
  try {
    cv.resize(src, dst, new cv.Size(valid[1], valid[0]), 0, 0, scale < 1 ? cv.INTER_AREA : cv.INTER_LINEAR);
    const padded = new Float32Array(inH * inW * 3);
    const rowBytes = valid[1] * 3;
    for (let y = 0; y < valid[0]; y++) {
      padded.set(dst.data.subarray(y * rowBytes, (y + 1) * rowBytes), y * inW * 3);
    }
    return {input: padded, placement: {imageSize: [h, w], validSize: valid}};
  } finally {
    src.delete();
    dst.delete();
  }
}

/** Bilinear weights of OpenCV's resize along one axis (half-pixel centres, edges clamped). */
function linearAxis(sourceSize, size) {
  const scale = 1 / (size / sourceSize);
  const low = new Int32Array(size), high = new Int32Array(size), weight = new Float64Array(size);
  for (let d = 0; d < size; d++) {
    let f = (d + 0.5) * scale - 0.5;
    let s = Math.floor(f);
    f -= s;
    if (s < 0) { s = 0; f = 0; }
    if (s >= sourceSize - 1) { s = sourceSize - 1; f = 0; }
    low[d] = s;
    high[d] = Math.min(s + 1, sourceSize - 1);
    weight[d] = f;
  }
  return {low, high, weight};
}

/** `restore_to_image`: crops the padding off an (H, W) prediction and resizes it bilinearly to the image. */
export function restoreToImage(depth, inputSize, placement) {
  const inW = inputSize[1];
  const [vh, vw] = placement.validSize;
  const [h, w] = placement.imageSize;
  const ys = linearAxis(vh, h), xs = linearAxis(vw, w);
  const out = new Float32Array(h * w);
  for (let y = 0; y < h; y++) {
    const r0 = ys.low[y] * inW, r1 = ys.high[y] * inW, b = ys.weight[y];
    for (let x = 0; x < w; x++) {
      const x0 = xs.low[x], x1 = xs.high[x], a = xs.weight[x];
      const top = depth[r0 + x0] * (1 - a) + depth[r0 + x1] * a;
      const bottom = depth[r1 + x0] * (1 - a) + depth[r1 + x1] * a;
      out[y * w + x] = top * (1 - b) + bottom * b;
    }
  }
  return out;
}

/** `focal_scale`: the factor from the network's depth of an image taken at `focalPx` to metres. */
export function focalScale(focalPx, placement, trainingFocalPx) {
  return focalPx * placement.validSize[1] / (placement.imageSize[1] * trainingFocalPx);
}

/** `colour_scale`: the 99th percentile of the valid depth (numpy's linear interpolation), 1 m if none. */
export function colourScale(depth) {
  const valid = Float64Array.from(depth.filter((d) => Number.isFinite(d) && d > 0)).sort();
  if (!valid.length) return 1;
  const at = 0.99 * (valid.length - 1), lo = Math.floor(at), hi = Math.min(lo + 1, valid.length - 1);
  return valid[lo] + (valid[hi] - valid[lo]) * (at - lo);
}

// ---------------------------------------------------------------------------------------------------------
// LiteRT.js: one runtime build at a time (threaded for WASM where the page is cross-origin isolated, JSPI for
// WebGPU, so that the ops WebGPU cannot run fall back to WASM one by one), and the models compiled on it.

// One compiled model at a time (`current`: its key and entry): each holds its own XNNPACK thread pool, and a
// switch of runtime builds with several alive stalled the threaded build's unloading.
const state = {runtime: null, current: null, files: new Map(), models: [], log: [], busy: Promise.resolve()};

function releaseCompiled() {
  state.current?.entry.model.delete();
  state.current = null;
}

function runtimeFor(backend) {
  if (backend === 'webgpu') return 'jspi';
  return globalThis.crossOriginIsolated ? 'threaded' : 'single';
}

async function ensureRuntime(backend) {
  const want = runtimeFor(backend);
  if (state.runtime === want) return;
  if (state.runtime !== null) {
    releaseCompiled();
    unloadLiteRt();
  }
  state.runtime = null;
  await loadLiteRt(WASM_DIR, want === 'threaded' ? {threads: true} : want === 'jspi' ? {jspi: true} : {});
  state.runtime = want;
}

/** Whether WebGPU gives this page an adapter; the reason when it does not. */
export async function webgpuStatus() {
  if (!('gpu' in navigator)) return {available: false, reason: 'this browser has no WebGPU (navigator.gpu)'};
  try {
    const adapter = await navigator.gpu.requestAdapter();
    if (!adapter) return {available: false, reason: 'WebGPU found no GPU adapter on this machine'};
    const info = adapter.info ?? {};
    return {available: await isWebGPUSupported(), vendor: info.vendor ?? '', architecture: info.architecture ?? ''};
  } catch (error) {
    return {available: false, reason: `WebGPU failed: ${error.message}`};
  }
}

// LiteRT logs how the GPU delegate split the graph; the page keeps what the console is told while it compiles.
for (const level of ['log', 'info', 'warn', 'error', 'debug']) {
  const original = console[level].bind(console);
  console[level] = (...args) => {
    state.log.push(args.map(String).join(' '));
    if (state.log.length > 2000) state.log.splice(0, 1000);
    original(...args);
  };
}

/**
 * Where a compiled model's ops run: `{backend, ops, gpu, cpu, fully, unsupported}`. On WebGPU from the GPU
 * delegate's own log of its partition ("N operations will run on the GPU, and the remaining M operations
 * will run on the CPU", and the ops it refused), which `isFullyAccelerated` does not reflect.
 */
function placementOf(backend, compiled, ops, log) {
  if (backend !== 'webgpu') return {backend, ops, gpu: 0, cpu: ops, fully: false, unsupported: {}};
  // After "Following operations are not supported by GPU delegate:", one "OP: reason" line per refusal.
  const unsupported = {};
  for (const line of log) {
    const m = line.match(/^([A-Z][A-Z_0-9]*): (.*)$/);
    if (m && !['INFO', 'WARNING', 'ERROR', 'VERBOSE'].includes(m[1])) {
      unsupported[m[1]] ??= {count: 0, reason: m[2].replace(/"[^"]*"/, '...')};
      unsupported[m[1]].count += 1;
    }
  }
  const split = log.map((line) => line.match(/(\d+) operations will run on the GPU, and the remaining (\d+) operations/))
    .filter(Boolean).pop();
  if (split) {
    const [gpu, cpu] = [Number(split[1]), Number(split[2])];
    return {backend, ops: gpu + cpu, gpu, cpu, fully: cpu === 0, unsupported};
  }
  // No partition logged: the delegate took the whole graph, or none of it.
  const fully = compiled.isFullyAccelerated;
  return {backend, ops, gpu: fully ? ops : 0, cpu: fully ? 0 : ops, fully, unsupported};
}

async function modelBytes(name) {
  if (!state.files.has(name)) {
    const response = await fetch(`/models/${encodeURIComponent(name)}`);
    if (!response.ok) throw new PageError(`${name}: the server answered ${response.status}`);
    state.files.set(name, new Uint8Array(await response.arrayBuffer()));
  }
  return state.files.get(name);
}

/** A model compiled for `backend`: `{model, info, placement, compileMs}`, cached. */
async function compiled(name, backend, threads) {
  const key = `${name}|${backend}|${threads}`;
  if (state.current?.key === key) return state.current.entry;
  const bytes = await modelBytes(name);
  const info = await checkedModel(bytes, name);
  await ensureRuntime(backend);
  releaseCompiled();
  const logStart = state.log.length;
  const started = performance.now();
  let model;
  try {
    model = await loadAndCompile(bytes.slice(), {accelerator: backend, cpuOptions: {numThreads: threads}});
  } catch (error) {
    throw new PageError(`${name}: LiteRT.js cannot compile it for ${backend}: ${error.message ?? error}`);
  }
  const entry = {model, info, compileMs: performance.now() - started,
    placement: placementOf(backend, model, info.ops, state.log.slice(logStart))};
  state.current = {key, entry};
  return entry;
}

function quantized(input, info) {
  const {dtype, scale, zeroPoint} = info.input;
  if (dtype === 'float32') return input;
  const Typed = TYPED[dtype];
  const [lo, hi] = dtype === 'uint8' ? [0, 255] : [-128, 127];
  const s = scale || 1;
  return Typed.from(input, (v) => Math.min(hi, Math.max(lo, roundHalfEven(v / s + zeroPoint))));
}

/** The network alone: depth in metres, (H, W) float32, of one (H, W, 3) float32 input in [0, 255]. */
async function runNetwork(entry, input) {
  const [h, w] = entry.info.inputSize;
  const tensor = new Tensor(quantized(input, entry.info), [1, h, w, 3]);
  let outputs = [], host = null;
  try {
    outputs = await entry.model.run(tensor);
    host = outputs[0].accelerator === 'wasm' ? outputs[0] : await outputs[0].copyTo('wasm');
    const raw = host.toTypedArray();
    const {dtype, scale, zeroPoint} = entry.info.output;
    return dtype === 'float32' ? Float32Array.from(raw) : Float32Array.from(raw, (v) => (v - zeroPoint) * scale);
  } finally {
    tensor.delete();
    for (const t of outputs) t.delete();
    if (host && !outputs.includes(host)) host.delete();
  }
}

function trainingFocal(info) {
  const focal = info.description?.training?.focal_px;
  return typeof focal === 'number' && focal > 0 ? focal : null;
}

/**
 * Depth of one RGB image: `{depth (h*w metres), network (H*W metres), placement, ms, placementOf}`.
 * `focalPx` rescales the depth to that camera, as `--focal-px` does.
 */
export async function predict({model, backend = 'wasm', threads = defaultThreads(), rgb, width, height,
  focalPx = null}) {
  await opencv();
  const entry = await compiled(model, backend, threads);
  const {input, placement} = fitToInput(rgb, height, width, entry.info.inputSize);
  if (!entry.warm) {  // a model's first run sets up its buffers and kernels: the latency shown is a steady run's
    await runNetwork(entry, input);
    entry.warm = true;
  }
  const started = performance.now();
  const network = await runNetwork(entry, input);
  const ms = performance.now() - started;
  let depth = restoreToImage(network, entry.info.inputSize, placement);
  if (focalPx !== null) {
    const trained = trainingFocal(entry.info);
    if (trained === null) {
      throw new PageError(`${model} does not record the focal length of its training camera, so its depth ` +
        'cannot be rescaled for another camera: leave the focal length empty');
    }
    const factor = Math.fround(focalScale(focalPx, placement, trained));
    depth = depth.map((d) => Math.fround(d * factor));
  }
  return {depth, network, placement, ms, compileMs: entry.compileMs, placementOf: entry.placement,
    description: entry.info.description};
}

/** The network on an input already at the model's size (the check against ai_edge_litert's output). */
export async function predictInput({model, backend = 'wasm', threads = defaultThreads(), input}) {
  const entry = await compiled(model, backend, threads);
  return {network: await runNetwork(entry, input), placementOf: entry.placement};
}

/** Where LiteRT.js runs a file's ops on `backend` (`placementOf`), from its compilation alone. */
export async function placement({model, backend = 'webgpu', threads = defaultThreads()}) {
  return (await compiled(model, backend, threads)).placement;
}

/** Median ms of `runs` runs after one warm-up, on a fixed input, and where the ops ran. */
export async function time({model, backend = 'wasm', threads = defaultThreads(), runs = TIMING_RUNS}) {
  const entry = await compiled(model, backend, threads);
  const [h, w] = entry.info.inputSize;
  const input = Float32Array.from({length: h * w * 3}, (_, i) => (i * 2654435761 % 251));
  await runNetwork(entry, input);
  const times = [];
  for (let i = 0; i < runs; i++) {
    const started = performance.now();
    await runNetwork(entry, input);
    times.push(performance.now() - started);
  }
  times.sort((a, b) => a - b);
  const [low, high] = [Math.floor((runs - 1) / 2), Math.ceil((runs - 1) / 2)];
  return {model, backend, threads, runtime: state.runtime, runs, times, medianMs: (times[low] + times[high]) / 2,
    compileMs: entry.compileMs, placement: entry.placement};
}

/** Decodes an image file (a URL or a Blob) to RGB as the page does: `{rgb, width, height}`. */
export async function decode(source, name = 'the photo') {
  const blob = typeof source === 'string' ? await (await fetch(source)).blob() : source;
  let bitmap;
  try {
    bitmap = await createImageBitmap(blob, {colorSpaceConversion: 'none', premultiplyAlpha: 'none'});
  } catch {
    throw new PageError(`${name} is not an image this browser can decode`);
  }
  return rgbOf(bitmap, bitmap.width, bitmap.height);
}

function rgbOf(source, width, height) {
  const canvas = new OffscreenCanvas(width, height);
  const context = canvas.getContext('2d', {willReadFrequently: true, colorSpace: 'srgb'});
  context.drawImage(source, 0, 0);
  const rgba = context.getImageData(0, 0, width, height).data;
  const rgb = new Uint8Array(width * height * 3);
  for (let i = 0, j = 0; i < rgba.length; i += 4, j += 3) {
    rgb[j] = rgba[i];
    rgb[j + 1] = rgba[i + 1];
    rgb[j + 2] = rgba[i + 2];
  }
  return {rgb, width, height};
}

function defaultThreads() {
  return Math.max(1, Math.min(navigator.hardwareConcurrency || 1, 8));
}

// ---------------------------------------------------------------------------------------------------------
// The page.

const $ = (id) => document.getElementById(id);
const view = {image: null, result: null, maxDepth: 1, camera: null};

function showError(error) {
  const message = error instanceof PageError ? error.message : `unexpected: ${error?.message ?? error}`;
  $('error').textContent = message;
  $('error').hidden = false;
  setStatus('');
  return message;
}

function clearError() {
  $('error').hidden = true;
  $('error').textContent = '';
}

function setStatus(text) {
  $('status').textContent = text;
}

function definitions(element, rows) {
  element.replaceChildren(...rows.flatMap(([key, value]) => {
    const dt = document.createElement('dt'), dd = document.createElement('dd');
    dt.textContent = key;
    dd.textContent = value;
    return [dt, dd];
  }));
}

function showMetadata(name, info) {
  const d = info.description;
  const rows = [['file', name], ['summary', summary(d)]];
  if (d) {
    rows.push(['variant', d.variant ?? '?'], ['backbone', d.backbone ?? '?'], ['format', d.format ?? '?']);
    const focal = trainingFocal(info);
    rows.push(['training focal', focal === null ? 'not recorded' : `${focal.toFixed(1)} px at the input`]);
  }
  rows.push(['input', `${info.input.shape.join('x')} ${info.input.dtype}` +
    (info.input.scale ? `, scale ${info.input.scale}, zero point ${info.input.zeroPoint}` : '')]);
  rows.push(['output', `${info.output.shape.join('x')} ${info.output.dtype}`], ['operators', String(info.ops)]);
  rows.push(['content digest', info.digest === 'holds' ? 'holds (SHA-256, as its export recorded it)' : 'none recorded']);
  definitions($('metadata'), rows);
  $('focal').placeholder = trainingFocal(info) === null ? 'not recorded' : "the training camera's";
}

function placementText(p) {
  if (p.backend !== 'webgpu') return `all ${p.ops} on WASM`;
  return p.fully ? `all ${p.gpu} on WebGPU` : `${p.gpu} on WebGPU, ${p.cpu} on WASM`;
}

function drawImage(image) {
  const canvas = $('input-canvas');
  canvas.width = image.width;
  canvas.height = image.height;
  const rgba = new Uint8ClampedArray(image.width * image.height * 4);
  for (let i = 0, j = 0; j < image.rgb.length; i += 4, j += 3) {
    rgba[i] = image.rgb[j];
    rgba[i + 1] = image.rgb[j + 1];
    rgba[i + 2] = image.rgb[j + 2];
    rgba[i + 3] = 255;
  }
  canvas.getContext('2d').putImageData(new ImageData(rgba, image.width, image.height), 0, 0);
}

/** The colour-mapped depth (magma, reversed: near is bright) and its legend in metres, as colorize_depth. */
function drawDepth(depth, width, height, maxDepth) {
  const cv = globalThis.cv;
  const top = Math.max(maxDepth, 1e-3);
  const levels = new Uint8Array(depth.length);
  for (let i = 0; i < depth.length; i++) {
    const d = Number.isFinite(depth[i]) && depth[i] > 0 ? depth[i] : 0;
    levels[i] = roundHalfEven((1 - Math.min(1, Math.max(0, d / top))) * 255);
  }
  const gray = cv.matFromArray(height, width, cv.CV_8UC1, levels);
  const colour = new cv.Mat();
  try {
    cv.applyColorMap(gray, colour, cv.COLORMAP_MAGMA);
    const rgba = new Uint8ClampedArray(width * height * 4);
    for (let i = 0; i < depth.length; i++) {
      const valid = Number.isFinite(depth[i]) && depth[i] > 0;
      rgba[4 * i] = valid ? colour.data[3 * i + 2] : 0;
      rgba[4 * i + 1] = valid ? colour.data[3 * i + 1] : 0;
      rgba[4 * i + 2] = valid ? colour.data[3 * i] : 0;
      rgba[4 * i + 3] = 255;
    }
    const canvas = $('depth-canvas');
    canvas.width = width;
    canvas.height = height;
    canvas.getContext('2d').putImageData(new ImageData(rgba, width, height), 0, 0);
  } finally {
    gray.delete();
    colour.delete();
  }
  drawLegend(height, top);
}

function drawLegend(height, top) {
  const cv = globalThis.cv;
  const canvas = $('legend-canvas');
  canvas.height = height;
  const context = canvas.getContext('2d');
  context.fillStyle = '#fff';
  context.fillRect(0, 0, canvas.width, height);
  const ramp = cv.matFromArray(height, 1, cv.CV_8UC1,
    Uint8Array.from({length: height}, (_, y) => roundHalfEven((y / Math.max(1, height - 1)) * 255)));
  const colour = new cv.Mat();
  try {
    cv.applyColorMap(ramp, colour, cv.COLORMAP_MAGMA);
    for (let y = 0; y < height; y++) {
      context.fillStyle = `rgb(${colour.data[3 * y + 2]},${colour.data[3 * y + 1]},${colour.data[3 * y]})`;
      context.fillRect(4, y, 14, 1);
    }
  } finally {
    ramp.delete();
    colour.delete();
  }
  // The legend is drawn at the depth's own height; on screen it takes the depth's displayed height.
  canvas.style.height = `${$('depth-canvas').getBoundingClientRect().height}px`;
  const digits = top >= 10 ? 0 : 1;
  context.fillStyle = '#000';
  context.font = `${Math.max(10, Math.min(16, height / 12))}px sans-serif`;
  for (let k = 0; k < 5; k++) {
    const y = Math.round((1 - k / 4) * (height - 1));
    context.fillRect(18, y, 4, 1);
    context.textBaseline = k === 0 ? 'bottom' : k === 4 ? 'top' : 'middle';
    context.fillText(`${(k / 4 * top).toFixed(digits)} m`, 24, y);
  }
}

function showResult(name, backend, result, image) {
  view.result = {depth: result.depth, width: image.width, height: image.height};
  view.maxDepth = colourScale(result.depth);
  drawDepth(result.depth, image.width, image.height, view.maxDepth);
  let lo = Infinity, hi = -Infinity;
  for (const d of result.depth) { if (d < lo) lo = d; if (d > hi) hi = d; }
  definitions($('run'), [
    ['backend', `${backend} (${state.runtime} LiteRT.js build)`],
    ['latency', `${result.ms.toFixed(1)} ms (network), compile ${result.compileMs.toFixed(0)} ms`],
    ['ops', placementText(result.placementOf)],
    ['depth', `${lo.toFixed(2)}-${hi.toFixed(2)} m`],
    ['camera', focalValue() === null ? 'the training camera is assumed' : `fx ${focalValue()} px, depth rescaled`],
  ]);
  setStatus(`${name} on ${backend}: ${result.ms.toFixed(1)} ms`);
}

function focalValue() {
  const text = $('focal').value.trim();
  if (!text) return null;
  const value = Number(text);
  if (!Number.isFinite(value) || value <= 0) {
    throw new PageError(`the focal length must be a number of pixels > 0, got "${text}"`);
  }
  return value;
}

function threadsValue() {
  const value = Number($('threads').value);
  if (!Number.isInteger(value) || value < 1) throw new PageError(`CPU threads must be a whole number >= 1`);
  return value;
}

/** Runs `task` after whatever the page is doing, reporting its failure on the page. */
function queued(task) {
  state.busy = state.busy.then(async () => {
    try {
      clearError();
      await task();
    } catch (error) {
      showError(error);
    }
  });
  return state.busy;
}

async function runOnView() {
  if (!view.image) return;
  const name = $('model').value, backend = $('backend').value;
  setStatus(`running ${name} on ${backend}…`);
  const result = await predict({model: name, backend, threads: threadsValue(), rgb: view.image.rgb,
    width: view.image.width, height: view.image.height, focalPx: focalValue()});
  showResult(name, backend, result, view.image);
}

async function selectModel(name) {
  const info = await checkedModel(await modelBytes(name), name);
  showMetadata(name, info);
}

async function openPhoto(file) {
  stopCamera();
  setStatus(`decoding ${file.name}…`);
  view.image = await decode(file, file.name);
  drawImage(view.image);
  await runOnView();
}

async function openTflite(file) {
  const bytes = new Uint8Array(await file.arrayBuffer());
  await checkedModel(bytes, file.name);  // refused here, with the reason, unless it is an intact BANet .tflite
  const name = `local: ${file.name}`;
  state.files.set(name, bytes);
  if (state.current?.key.startsWith(`${name}|`)) releaseCompiled();  // a new file under the same name
  if (![...$('model').options].some((o) => o.value === name)) $('model').add(new Option(name, name));
  $('model').value = name;
  await selectModel(name);
  await runOnView();
}

function stopCamera() {
  if (!view.camera) return;
  view.camera.getTracks().forEach((t) => t.stop());
  view.camera = null;
  $('video').hidden = true;
  $('camera').textContent = 'Use the camera';
}

async function startCamera() {
  if (!navigator.mediaDevices?.getUserMedia) throw new PageError('this browser gives the page no camera');
  try {
    view.camera = await navigator.mediaDevices.getUserMedia({video: true, audio: false});
  } catch (error) {
    throw new PageError(`no camera: ${error.message}`);
  }
  const video = $('video');
  video.srcObject = view.camera;
  await video.play();
  $('camera').textContent = 'Stop the camera';
  const frame = async () => {
    if (!view.camera) return;
    if (video.videoWidth) {
      view.image = rgbOf(video, video.videoWidth, video.videoHeight);
      drawImage(view.image);
      await queued(runOnView);
    }
    if (view.camera) requestAnimationFrame(frame);
  };
  requestAnimationFrame(frame);
}

function showTimings(rows, best) {
  $('timings').tBodies[0].replaceChildren(...rows.map((row) => {
    const tr = document.createElement('tr');
    if (row === best) tr.className = 'best';
    for (const text of [row.model, row.backend, row.error ?? row.medianMs.toFixed(1),
      row.placement ? placementText(row.placement) : '']) {
      const td = document.createElement('td');
      td.textContent = text;
      tr.append(td);
    }
    return tr;
  }));
}

/**
 * Times every file on every backend this browser has and returns the fastest `{model, backend}`; the
 * page's default. Kept per browser and file in localStorage, so that the timing runs once.
 */
export async function pickDefault({threads = defaultThreads(), backends = null, runs = TIMING_RUNS} = {}) {
  backends ??= ['wasm', ...((await webgpuStatus()).available ? ['webgpu'] : [])];
  const rows = [];
  let best = null;
  for (const backend of backends) {
    for (const {name, size_bytes: size} of state.models) {
      const key = `banet-timing|${navigator.userAgent}|${backend}|${threads}|${name}|${size}`;
      let row = JSON.parse(localStorage.getItem(key) ?? 'null');
      if (!row) {
        setStatus(`timing ${name} on ${backend} (${rows.length + 1} of ${backends.length * state.models.length})…`);
        try {
          row = await time({model: name, backend, threads, runs});
          localStorage.setItem(key, JSON.stringify(row));
        } catch (error) {
          row = {model: name, backend, error: error instanceof PageError ? error.message : String(error)};
        }
      }
      rows.push(row);
      if (!row.error && (!best || row.medianMs < best.medianMs)) best = row;
      showTimings(rows, best);
    }
  }
  return {best, rows};
}

async function start() {
  const params = new URLSearchParams(location.search);
  $('threads').value = params.get('threads') ?? defaultThreads();
  const response = await fetch('/models/index.json');
  state.models = await response.json();
  for (const {name} of state.models) $('model').add(new Option(name, name));
  const gpu = await webgpuStatus();
  if (!gpu.available) {
    $('backend').querySelector('option[value=webgpu]').disabled = true;
    $('backend').querySelector('option[value=webgpu]').textContent = `WebGPU (unavailable: ${gpu.reason})`;
  }
  await opencv();
  let choice = {model: params.get('model'), backend: params.get('backend')};
  if (choice.backend === 'webgpu' && !gpu.available) {
    showError(new PageError(`WebGPU is not available here (${gpu.reason}); running on WASM instead`));
    choice.backend = 'wasm';
  }
  if (!choice.model) {
    const {best} = await pickDefault({threads: threadsValue(), backends: choice.backend ? [choice.backend] : null});
    choice = best ? {model: best.model, backend: best.backend} : {model: state.models[0]?.name, backend: 'wasm'};
  }
  $('model').value = choice.model;
  $('backend').value = choice.backend ?? 'wasm';
  await selectModel(choice.model);
  setStatus(`ready: ${choice.model} on ${$('backend').value}, ${threadsValue()} thread(s)` +
    (globalThis.crossOriginIsolated ? '' : ' (not cross-origin isolated: WASM runs on one thread)'));
}

function wire() {
  $('model').addEventListener('change', () => queued(async () => { await selectModel($('model').value); await runOnView(); }));
  $('backend').addEventListener('change', () => queued(runOnView));
  $('focal').addEventListener('change', () => queued(runOnView));
  $('threads').addEventListener('change', () => queued(runOnView));
  $('photo').addEventListener('change', (event) => {
    const [file] = event.target.files;
    if (file) queued(() => openPhoto(file));
  });
  $('tflite').addEventListener('change', (event) => {
    const [file] = event.target.files;
    if (file) queued(() => openTflite(file));
  });
  $('camera').addEventListener('click', () => queued(() => (view.camera ? stopCamera() : startCamera())));
  const drop = $('drop');
  drop.addEventListener('dragover', (event) => { event.preventDefault(); drop.classList.add('over'); });
  drop.addEventListener('dragleave', () => drop.classList.remove('over'));
  drop.addEventListener('drop', (event) => {
    event.preventDefault();
    drop.classList.remove('over');
    const [file] = event.dataTransfer.files;
    if (!file) return;
    queued(() => (file.name.toLowerCase().endsWith('.tflite') ? openTflite(file) : openPhoto(file)));
  });
  $('depth-canvas').addEventListener('mousemove', (event) => {
    if (!view.result) return;
    const canvas = event.target, box = canvas.getBoundingClientRect();
    const x = Math.floor((event.clientX - box.left) * canvas.width / box.width);
    const y = Math.floor((event.clientY - box.top) * canvas.height / box.height);
    if (x < 0 || y < 0 || x >= view.result.width || y >= view.result.height) return;
    $('pointer').textContent = `${view.result.depth[y * view.result.width + x].toFixed(2)} m at (${x}, ${y})`;
  });
  $('depth-canvas').addEventListener('mouseleave', () => { $('pointer').textContent = ''; });
  window.addEventListener('unhandledrejection', (event) => { event.preventDefault(); showError(event.reason); });
}

/** For tests and benchmarks: the page's own functions, and its error message for anything they throw. */
function api(fn) {
  return async (...args) => {
    try {
      return {ok: true, value: await fn(...args)};
    } catch (error) {
      return {ok: false, error: showError(error)};
    }
  };
}

function toBase64(typed) {
  const bytes = new Uint8Array(typed.buffer, typed.byteOffset, typed.byteLength);
  let text = '';
  for (let i = 0; i < bytes.length; i += 32768) text += String.fromCharCode(...bytes.subarray(i, i + 32768));
  return btoa(text);
}

function fromBase64(text) {
  return Uint8Array.from(atob(text), (c) => c.charCodeAt(0));
}

/** `predict` with the RGB pixels in base64 and the depth maps returned in base64 (float32, little-endian). */
async function predictEncoded({rgb, ...options}) {
  const result = await predict({...options, rgb: fromBase64(rgb)});
  return {...result, depth: toBase64(result.depth), network: toBase64(result.network)};
}

/** `decode` of base64 file bytes, the RGB pixels returned in base64. */
async function decodeEncoded({bytes, name, type = ''}) {
  const image = await decode(new Blob([fromBase64(bytes)], {type}), name);
  return {...image, rgb: toBase64(image.rgb)};
}

function asFile({bytes, name}) {
  return new File([fromBase64(bytes)], name);
}

wire();
const ready = queued(start);
window.banet = {
  ready,
  PageError,
  readModel: api(async (name) => checkedModel(await modelBytes(name), name)),
  predict: api(predict),
  predictInput: api(predictInput),
  time: api(time),
  placement: api(placement),
  decode: api(decode),
  pickDefault: api(pickDefault),
  webgpuStatus,
  predictEncoded: api(predictEncoded),
  decodeEncoded: api(decodeEncoded),
  openPhoto: api((file) => openPhoto(asFile(file))),
  openTflite: api((file) => openTflite(asFile(file))),
  choice: () => ({model: $('model').value, backend: $('backend').value}),
  timings: () => [...$('timings').tBodies[0].rows].map((row) => [...row.cells].map((cell) => cell.textContent)),
  errorText: () => ($('error').hidden ? '' : $('error').textContent),
  log: () => state.log.slice(),
};
