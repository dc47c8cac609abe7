// cdsmvs viewer: plain WebGL2, no libraries. Reads data/meta.json, draws level 0 of the cloud's
// subsample pyramid at once and fetches further levels as one zooms in (docs/viewer.md).
'use strict';

const statusEl = document.getElementById('status');
const errorsEl = document.getElementById('errors');
const errors = [];
function reportError(msg) {
  errors.push(String(msg));
  statusEl.dataset.errors = String(errors.length);
  errorsEl.textContent = errors.join('\n');
}
window.addEventListener('error', (e) => reportError(e.message || e));
window.addEventListener('unhandledrejection', (e) => reportError((e.reason && e.reason.message) || e.reason));
function setStatus(state, text) {
  statusEl.dataset.state = state;
  statusEl.textContent = text;
}

// ---- small vector and matrix helpers (column-major 4x4) ----
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => { const l = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / l, a[1] / l, a[2] / l]; };
function perspective(fovy, aspect, near, far) {
  const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
  return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0];
}
function lookAt(eye, target, up) {
  const z = norm(sub(eye, target)), x = norm(cross(up, z)), y = cross(z, x);
  return [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
    -dot(x, eye), -dot(y, eye), -dot(z, eye), 1];
}
function mul(a, b) {
  const o = new Array(16).fill(0);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) for (let k = 0; k < 4; k++) o[c * 4 + r] += a[k * 4 + r] * b[c * 4 + k];
  return o;
}
function project(m, p, w, h) {
  const x = m[0] * p[0] + m[4] * p[1] + m[8] * p[2] + m[12];
  const y = m[1] * p[0] + m[5] * p[1] + m[9] * p[2] + m[13];
  const ww = m[3] * p[0] + m[7] * p[1] + m[11] * p[2] + m[15];
  if (ww <= 0) return null;
  return [(x / ww * 0.5 + 0.5) * w, (0.5 - y / ww * 0.5) * h];
}

// ---- GL programs ----
const canvas = document.getElementById('gl');
const gl = canvas.getContext('webgl2', { antialias: false, preserveDrawingBuffer: true });
const POINT_VS = `#version 300 es
in vec3 a_pos; in vec3 a_col; in vec3 a_nrm; in float a_conf;
uniform mat4 u_mvp; uniform vec3 u_min; uniform vec3 u_ext; uniform int u_mode; uniform float u_size;
uniform vec3 u_up; uniform vec2 u_h;
out vec3 v_col;
vec3 viridis(float t) {
  t = clamp(t, 0.0, 1.0);
  vec3 c0 = vec3(0.267, 0.005, 0.329), c1 = vec3(0.128, 0.567, 0.551), c2 = vec3(0.993, 0.906, 0.144);
  return t < 0.5 ? mix(c0, c1, t * 2.0) : mix(c1, c2, t * 2.0 - 1.0);
}
void main() {
  vec3 p = u_min + a_pos * u_ext;
  gl_Position = u_mvp * vec4(p, 1.0);
  gl_PointSize = u_size;
  if (u_mode == 0) v_col = a_col;
  else if (u_mode == 1) v_col = normalize(a_nrm + vec3(1e-6)) * 0.5 + 0.5;
  else if (u_mode == 2) v_col = viridis((dot(p, u_up) - u_h.x) / max(u_h.y - u_h.x, 1e-9));
  else v_col = a_conf > 0.0 ? viridis(a_conf) : vec3(0.35);
}`;
const POINT_FS = `#version 300 es
precision mediump float; in vec3 v_col; out vec4 o;
void main() { o = vec4(v_col, 1.0); }`;
const LINE_VS = `#version 300 es
in vec3 a_pos; uniform mat4 u_mvp;
void main() { gl_Position = u_mvp * vec4(a_pos, 1.0); }`;
const LINE_FS = `#version 300 es
precision mediump float; uniform vec3 u_color; out vec4 o;
void main() { o = vec4(u_color, 1.0); }`;

function program(vs, fs) {
  const p = gl.createProgram();
  for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error('shader: ' + gl.getShaderInfoLog(s));
    gl.attachShader(p, s);
  }
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error('program: ' + gl.getProgramInfoLog(p));
  const u = {};
  const n = gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS);
  for (let i = 0; i < n; i++) { const name = gl.getActiveUniform(p, i).name; u[name] = gl.getUniformLocation(p, name); }
  return { p, u, attr: (name) => gl.getAttribLocation(p, name) };
}

// ---- state ----
const S = {
  meta: null, levels: [], loading: false, points: 0, mode: 0, size: 2, frustums: true,
  target: [0, 0, 0], dist: 1, yaw: 0, pitch: 0, e1: [1, 0, 0], e2: [0, 1, 0], up: [0, 0, 1],
  startDist: 1, extent: 1, selected: -1, lines: null, lineCount: 0, hRange: [0, 1],
  dirty: true, mvp: null,
};

function eye() {
  const cp = Math.cos(S.pitch);
  const d = add(add(scale(S.e1, cp * Math.cos(S.yaw)), scale(S.e2, cp * Math.sin(S.yaw))), scale(S.up, Math.sin(S.pitch)));
  return add(S.target, scale(d, S.dist));
}

function uploadLevel(buf, n) {
  const vao = gl.createVertexArray();
  gl.bindVertexArray(vao);
  const vbo = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, vbo);
  gl.bufferData(gl.ARRAY_BUFFER, buf, gl.STATIC_DRAW);
  const P = S.points_prog;
  const attrib = (name, size, type, offset) => {
    const loc = P.attr(name);
    if (loc < 0) return;
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, size, type, true, 0, offset);
  };
  attrib('a_pos', 3, gl.UNSIGNED_SHORT, 0);
  attrib('a_col', 3, gl.UNSIGNED_BYTE, 6 * n);
  attrib('a_nrm', 3, gl.BYTE, 9 * n);
  attrib('a_conf', 1, gl.UNSIGNED_BYTE, 12 * n);
  gl.bindVertexArray(null);
  return { vao, n };
}

// A robust centre and size of the cloud from level 0: the 5-95 % box of its positions.
function frame(buf, n) {
  const q = new Uint16Array(buf, 0, 3 * n);
  const m = S.meta, lo = [], hi = [];
  const step = Math.max(1, Math.floor(n / 20000));
  for (let k = 0; k < 3; k++) {
    const v = [];
    for (let i = 0; i < n; i += step) v.push(q[3 * i + k]);
    v.sort((a, b) => a - b);
    const ext = m.bbox_max[k] - m.bbox_min[k];
    const at = (f) => m.bbox_min[k] + (v[Math.floor(f * (v.length - 1))] || 0) / 65535 * ext;
    lo.push(at(0.05)); hi.push(at(0.95));
  }
  return { centre: scale(add(lo, hi), 0.5), size: Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) || 1 };
}

async function fetchLevel(k) {
  const r = await fetch(`data/level/${k}.bin`);
  if (!r.ok) throw new Error(`level ${k}: HTTP ${r.status}`);
  const buf = await r.arrayBuffer();
  const n = S.meta.levels[k];
  if (buf.byteLength !== n * S.meta.bytes_per_point) throw new Error(`level ${k}: ${buf.byteLength} bytes for ${n} points`);
  return { buf, n };
}

// Level k beyond 1 is wanted once the view is this much closer than at the start.
function wantedLevels() {
  let k = 2;
  while (k < S.meta.levels.length && S.dist < S.startDist * Math.pow(0.8, k - 1)) k++;
  return Math.min(k, S.meta.levels.length);
}

async function loadMore() {
  if (S.loading) return;
  const want = wantedLevels();
  if (S.levels.length >= want) return;
  S.loading = true;
  try {
    const { buf, n } = await fetchLevel(S.levels.length);
    S.levels.push(uploadLevel(buf, n));
    S.points += n;
    showCount();
    S.dirty = true;
  } finally {
    S.loading = false;
  }
  loadMore();
}

function showCount() {
  statusEl.dataset.points = String(S.points);
  statusEl.textContent = `${S.points.toLocaleString()} of ${S.meta.points.toLocaleString()} points` +
    ` (${S.levels.length}/${S.meta.levels.length} levels)`;
}

// ---- cameras ----
function frustumLines() {
  const v = [];
  const s = S.extent * 0.06;
  for (const c of S.meta.views) {
    const [fx, , cx, , fy, cy] = c.k;
    const R = c.r, t = c.t;
    const world = (u, vv) => {
      const pc = [(u - cx) / fx * s - t[0], (vv - cy) / fy * s - t[1], s - t[2]];
      return [R[0] * pc[0] + R[3] * pc[1] + R[6] * pc[2], R[1] * pc[0] + R[4] * pc[1] + R[7] * pc[2], R[2] * pc[0] + R[5] * pc[1] + R[8] * pc[2]];
    };
    const corners = [world(0, 0), world(c.width, 0), world(c.width, c.height), world(0, c.height)];
    for (let i = 0; i < 4; i++) v.push(...c.center, ...corners[i], ...corners[i], ...corners[(i + 1) % 4]);
  }
  const vao = gl.createVertexArray();
  gl.bindVertexArray(vao);
  const vbo = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, vbo);
  gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(v), gl.STATIC_DRAW);
  const loc = S.lines_prog.attr('a_pos');
  gl.enableVertexAttribArray(loc);
  gl.vertexAttribPointer(loc, 3, gl.FLOAT, false, 0, 0);
  gl.bindVertexArray(null);
  S.lines = vao;
}

// ---- drawing ----
function draw() {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.floor(canvas.clientWidth * dpr), h = Math.floor(canvas.clientHeight * dpr);
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  gl.viewport(0, 0, w, h);
  gl.clearColor(32 / 255, 35 / 255, 40 / 255, 1);
  gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  gl.enable(gl.DEPTH_TEST);
  const proj = perspective(Math.PI / 4, w / Math.max(h, 1), S.dist * 0.01, S.dist * 100 + S.extent * 10);
  S.mvp = mul(proj, lookAt(eye(), S.target, S.up));
  const m = S.meta, P = S.points_prog;
  gl.useProgram(P.p);
  gl.uniformMatrix4fv(P.u.u_mvp, false, S.mvp);
  gl.uniform3fv(P.u.u_min, m.bbox_min);
  gl.uniform3fv(P.u.u_ext, sub(m.bbox_max, m.bbox_min));
  gl.uniform1i(P.u.u_mode, S.mode);
  gl.uniform1f(P.u.u_size, S.size * dpr);
  gl.uniform3fv(P.u.u_up, S.up);
  gl.uniform2fv(P.u.u_h, S.hRange);
  for (const l of S.levels) { gl.bindVertexArray(l.vao); gl.drawArrays(gl.POINTS, 0, l.n); }
  if (S.frustums && S.lines) {
    const L = S.lines_prog;
    gl.useProgram(L.p);
    gl.uniformMatrix4fv(L.u.u_mvp, false, S.mvp);
    gl.bindVertexArray(S.lines);
    gl.uniform3fv(L.u.u_color, [0.9, 0.55, 0.2]);
    gl.drawArrays(gl.LINES, 0, m.views.length * 16);
    if (S.selected >= 0) {
      gl.uniform3fv(L.u.u_color, [1, 1, 0.3]);
      gl.drawArrays(gl.LINES, S.selected * 16, 16);
    }
  }
  gl.bindVertexArray(null);
}

function loop() {
  if (S.dirty) { S.dirty = false; draw(); }
  requestAnimationFrame(loop);
}

// ---- the view panel ----
const NAMES = { image: 'image', depth: 'depth', conf1: 'confidence 1', conf2: 'confidence 2', conf3: 'confidence 3', mask: 'mask' };
async function openView(i) {
  const v = S.meta.views[i];
  if (!v) return;
  S.selected = i;
  S.dirty = true;
  document.querySelectorAll('#views li').forEach((li, j) => li.classList.toggle('selected', j === i));
  const panel = document.getElementById('panel');
  panel.hidden = false;
  panel.dataset.view = String(i);
  document.getElementById('panel-title').textContent = `view ${i}: ${v.name}`;
  const pics = document.getElementById('panel-pictures');
  pics.textContent = '';
  for (const kind of v.pictures) {
    const fig = document.createElement('figure');
    const img = document.createElement('img');
    img.dataset.kind = kind;
    img.alt = NAMES[kind] || kind;
    img.onload = () => { img.dataset.loaded = String(img.naturalWidth); };
    img.onerror = () => reportError(`view ${i}: ${kind} did not load`);
    img.src = `data/view/${i}/${kind}.png`;
    const cap = document.createElement('figcaption');
    cap.textContent = NAMES[kind] || kind;
    fig.append(img, cap);
    pics.append(fig);
  }
  const table = document.getElementById('panel-stats');
  table.textContent = '';
  const r = await fetch(`data/view/${i}/stats.json`);
  if (!r.ok) throw new Error(`view ${i}: stats HTTP ${r.status}`);
  const st = await r.json();
  const rows = [
    ['size', `${st.width} x ${st.height}`],
    ['valid pixels', st.valid_pixels == null ? 'no depth map' : `${st.valid_pixels.toLocaleString()} (${(100 * st.valid_pixels / st.pixels).toFixed(1)} %)`],
    ['depth range (2-98 %)', st.depth_range ? st.depth_range.map((d) => d.toPrecision(5)).join(' - ') : '-'],
    ['median last-stage confidence', st.median_confidence == null ? '-' : st.median_confidence.toFixed(3)],
    ['cloud points its depth confirms', st.cloud_points_confirmed == null ? '-' : st.cloud_points_confirmed.toLocaleString()],
  ];
  for (const [k, val] of rows) {
    const tr = table.insertRow();
    tr.insertCell().textContent = k;
    tr.insertCell().textContent = val;
  }
  table.dataset.loaded = '1';
}

function pick(x, y) {
  if (!S.mvp) return -1;
  let best = -1, bestD = 15;
  S.meta.views.forEach((v, i) => {
    const p = project(S.mvp, v.center, canvas.clientWidth, canvas.clientHeight);
    if (!p) return;
    const d = Math.hypot(p[0] - x, p[1] - y);
    if (d < bestD) { bestD = d; best = i; }
  });
  return best;
}

// ---- input ----
function controls() {
  let drag = null;
  canvas.addEventListener('contextmenu', (e) => e.preventDefault());
  canvas.addEventListener('pointerdown', (e) => {
    drag = { x: e.clientX, y: e.clientY, x0: e.clientX, y0: e.clientY, pan: e.button === 2 || e.shiftKey };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener('pointermove', (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) {
      const f = norm(sub(S.target, eye())), right = norm(cross(f, S.up)), upv = cross(right, f);
      const k = S.dist * 0.0015;
      S.target = add(S.target, add(scale(right, -dx * k), scale(upv, dy * k)));
    } else {
      S.yaw -= dx * 0.005;
      S.pitch = Math.max(-1.55, Math.min(1.55, S.pitch + dy * 0.005));
    }
    S.dirty = true;
  });
  canvas.addEventListener('pointerup', (e) => {
    if (drag && Math.hypot(e.clientX - drag.x0, e.clientY - drag.y0) < 4) {
      const i = pick(e.clientX, e.clientY);
      if (i >= 0) openView(i).catch((err) => reportError(err.message));
    }
    drag = null;
  });
  canvas.addEventListener('wheel', (e) => {
    e.preventDefault();
    S.dist *= Math.exp(e.deltaY * 0.001);
    S.dirty = true;
    loadMore().catch((err) => reportError(err.message));
  }, { passive: false });
  document.getElementById('colour').addEventListener('change', (e) => { S.mode = Number(e.target.value); S.dirty = true; });
  document.getElementById('size').addEventListener('input', (e) => { S.size = Number(e.target.value); S.dirty = true; });
  document.getElementById('frustums').addEventListener('change', (e) => { S.frustums = e.target.checked; S.dirty = true; });
  document.getElementById('panel-close').addEventListener('click', () => {
    document.getElementById('panel').hidden = true;
    S.selected = -1;
    S.dirty = true;
  });
  window.addEventListener('resize', () => { S.dirty = true; });
  window.addEventListener('hashchange', openFromHash);
}

// The address's #view=I opens a view's panel; #frustums=0 hides the cameras, #size=N sets the point size.
function openFromHash() {
  const f = /frustums=0/.test(location.hash), sz = /size=([\d.]+)/.exec(location.hash);
  if (f) { S.frustums = false; document.getElementById('frustums').checked = false; S.dirty = true; }
  if (sz) { S.size = Number(sz[1]); document.getElementById('size').value = sz[1]; S.dirty = true; }
  const m = /view=(\d+)/.exec(location.hash);
  if (m) openView(Number(m[1])).catch((err) => reportError(err.message));
}

async function main() {
  if (!gl) { setStatus('error', 'this browser has no WebGL2'); reportError('no WebGL2'); return; }
  S.points_prog = program(POINT_VS, POINT_FS);
  S.lines_prog = program(LINE_VS, LINE_FS);
  const r = await fetch('data/meta.json');
  if (!r.ok) throw new Error(`meta.json: HTTP ${r.status}`);
  const m = await r.json();
  S.meta = m;
  document.getElementById('title').textContent = m.title;
  document.title = `${m.title} - cdsmvs viewer`;
  const conf = document.querySelector('#colour option[value="3"]');
  if (!m.has_confidence) { conf.disabled = true; conf.textContent = 'confidence (give --depth-dir or --work)'; }
  S.up = norm(m.up);
  const list = document.getElementById('views');
  m.views.forEach((v, i) => {
    const li = document.createElement('li');
    li.textContent = v.name === String(i) ? v.name : `${i}: ${v.name}`;
    li.addEventListener('click', () => openView(i).catch((err) => reportError(err.message)));
    list.append(li);
  });
  if (m.levels.length === 0) { setStatus('drawn', 'the cloud has no points'); return; }
  const first = await fetchLevel(0);
  const f = frame(first.buf, first.n);
  S.target = f.centre;
  S.extent = f.size;
  // Start from where the cameras are (the photographs' side), else from above the cloud.
  const anyAxis = Math.abs(S.up[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
  S.e1 = norm(cross(S.up, anyAxis));
  S.e2 = cross(S.up, S.e1);
  let dir = norm(add(scale(S.e1, 1), scale(S.up, 0.8)));
  let dist = f.size * 1.4;
  if (m.views.length) {
    let c = [0, 0, 0];
    for (const v of m.views) c = add(c, v.center);
    c = scale(c, 1 / m.views.length);
    const d = sub(c, S.target);
    // A step behind the cameras' mean, so that they are in the picture too.
    if (Math.hypot(...d) > 1e-9) { dir = norm(d); dist = Math.min(Math.hypot(...d) * 1.6, f.size * 4); }
  }
  S.pitch = Math.asin(Math.max(-1, Math.min(1, dot(dir, S.up))));
  S.yaw = Math.atan2(dot(dir, S.e2), dot(dir, S.e1));
  S.dist = S.startDist = dist;
  let hs = [Infinity, -Infinity];
  for (let c = 0; c < 8; c++) {
    const p = [0, 1, 2].map((k) => ((c >> k) & 1 ? m.bbox_max[k] : m.bbox_min[k]));
    const h = dot(p, S.up);
    hs = [Math.min(hs[0], h), Math.max(hs[1], h)];
  }
  const hc = dot(f.centre, S.up);
  S.hRange = [Math.max(hs[0], hc - f.size / 2), Math.min(hs[1], hc + f.size / 2)];
  S.levels.push(uploadLevel(first.buf, first.n));
  S.points = first.n;
  if (m.views.length) frustumLines();
  draw();
  // Milliseconds since the navigation started (performance.now's origin), with the picture on screen.
  gl.finish();
  statusEl.dataset.firstMs = performance.now().toFixed(0);
  // For scripts/viewer_first_picture.py, which reads the title over the DevTools /json list.
  if (/measure/.test(location.hash)) document.title = `first-picture-ms=${statusEl.dataset.firstMs}`;
  setStatus('drawn', '');
  showCount();
  requestAnimationFrame(loop);
  openFromHash();
  loadMore().catch((err) => reportError(err.message));
}

controls();
main().catch((e) => { setStatus('error', String(e.message || e)); reportError(e.message || e); });
