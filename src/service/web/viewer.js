// roimesh mesh viewer: parses the binary preview (`RMPV`) and draws it with WebGL.
//
// The mesh is faceted and every triangle carries its own cell's quality and region, so
// vertices are duplicated per triangle (flat normals and flat attributes without
// derivatives or `flat` varyings). That also means plain drawArrays: no index buffer, so
// no 16-bit index limit, and GLSL ES 1.00 shaders run unchanged on WebGL 2 and WebGL 1.

// Colours shared with the page (legend, histogram), so there is one source of truth.
export const COLOURS = {
  roi: [0.89, 0.47, 0.11],      // region of interest: orange
  rest: [0.62, 0.70, 0.78],     // rest of the organ: grey-blue
  worst: [0.93, 0.0, 0.82],     // worst cells: magenta, outside the quality ramp
  background: [1, 1, 1],
};

// Scaled-Jacobian ramp over [0, 1] (ColorBrewer RdYlBu, a perceptual diverging scale):
// low = red, high = blue; values <= 0 (inverted cells) get INVERTED, a darker red.
export const RAMP = [[0.843, 0.188, 0.153], [0.988, 0.553, 0.349], [0.996, 0.878, 0.565],
  [0.671, 0.851, 0.914], [0.271, 0.459, 0.706]];
export const INVERTED = [0.40, 0.0, 0.05];

/** The ramp colour of a scaled Jacobian as [r, g, b] in 0..1 (mirrors the shader). */
export function qualityRgb(q) {
  if (!(q > 0)) return INVERTED;
  const t = Math.min(q, 1) * (RAMP.length - 1), i = Math.min(Math.floor(t), RAMP.length - 2);
  const f = t - i;
  return RAMP[i].map((c, k) => c + (RAMP[i + 1][k] - c) * f);
}
export const css = (rgb) => `rgb(${rgb.map((c) => Math.round(c * 255)).join(',')})`;

/** Parses a preview body; throws with a readable message when it is not one. */
export function parsePreview(buffer) {
  const view = new DataView(buffer);
  const magic = String.fromCharCode(...new Uint8Array(buffer, 0, Math.min(4, buffer.byteLength)));
  if (buffer.byteLength < 12 || magic !== 'RMPV') throw new Error('not a roimesh preview');
  const version = view.getUint32(4, true);
  if (version !== 1) throw new Error(`unsupported preview version ${version}`);
  const headerLen = view.getUint32(8, true);
  if (12 + headerLen > buffer.byteLength) throw new Error('truncated preview header');
  // header_len may or may not count the zero padding: strip NULs, then align.
  const text = new TextDecoder().decode(new Uint8Array(buffer, 12, headerLen)).replace(/\0+$/, '');
  const header = JSON.parse(text);
  const P = header.points, T = header.boundary_triangles + header.worst_triangles +
    (header.clip_triangles || 0);
  let off = (12 + headerLen + 3) & ~3;
  const need = off + 12 * P + 12 * T + 4 * T + T;
  if (buffer.byteLength < need) throw new Error(`truncated preview (${buffer.byteLength} < ${need} bytes)`);
  const take = (Kind, n, size) => { const a = new Kind(buffer, off, n); off += n * size; return a; };
  const positions = take(Float32Array, 3 * P, 4);
  const triangles = take(Uint32Array, 3 * T, 4);
  const quality = take(Float32Array, T, 4);
  const region = take(Uint8Array, T, 1);
  for (let i = 0; i < triangles.length; i++) {
    if (triangles[i] >= P) throw new Error(`triangle index ${triangles[i]} out of range`);
  }
  return { header, positions, triangles, quality, region };
}

// GLSL ES 1.00: accepted by WebGL 2 and WebGL 1 alike.
const VERTEX = `
attribute vec3 a_pos; attribute vec3 a_nrm; attribute vec2 a_attr;
uniform mat4 u_mvp; uniform mat3 u_rot;
varying vec3 v_nrm; varying vec3 v_pos; varying vec2 v_attr;
void main() {
  gl_Position = u_mvp * vec4(a_pos, 1.0);
  v_nrm = u_rot * a_nrm; v_pos = a_pos; v_attr = a_attr;
}`;
const FRAGMENT = `
#ifdef GL_FRAGMENT_PRECISION_HIGH
precision highp float;
#else
precision mediump float;
#endif
varying vec3 v_nrm; varying vec3 v_pos; varying vec2 v_attr;
uniform int u_mode;        // 0 region, 1 scaled Jacobian, 2 solid u_colour
uniform vec4 u_clip;       // axis unit vector, plane position; discard dot(pos, axis) > w
uniform bool u_clipOn;
uniform vec3 u_colour; uniform vec3 u_roi; uniform vec3 u_rest; uniform vec3 u_inverted;
uniform vec3 u_ramp[5];
uniform float u_alpha;
vec3 ramp(float q) {
  if (q <= 0.0) return u_inverted;
  float t = clamp(q, 0.0, 1.0) * 4.0;
  vec3 c = mix(u_ramp[0], u_ramp[1], clamp(t, 0.0, 1.0));
  c = mix(c, u_ramp[2], clamp(t - 1.0, 0.0, 1.0));
  c = mix(c, u_ramp[3], clamp(t - 2.0, 0.0, 1.0));
  return mix(c, u_ramp[4], clamp(t - 3.0, 0.0, 1.0));
}
void main() {
  if (u_clipOn && dot(v_pos, u_clip.xyz) > u_clip.w) discard;
  vec3 base = u_mode == 0 ? mix(u_rest, u_roi, v_attr.y) : u_mode == 1 ? ramp(v_attr.x) : u_colour;
  // Two-sided headlight plus a key light from the upper left: inner faces of cut cells
  // face either way, so the normal is turned towards the viewer.
  vec3 n = normalize(v_nrm);
  if (n.z < 0.0) n = -n;
  float light = 0.30 + 0.45 * n.z + 0.25 * max(dot(n, normalize(vec3(-0.4, 0.6, 0.7))), 0.0);
  gl_FragColor = vec4(base * light, u_alpha);
}`;

const FOV = Math.PI / 5;
const FLOATS = 8; // per vertex: position 3, normal 3, quality, region

// 3x3 column-major helpers.
const mul3 = (a, b) => {
  const r = new Float32Array(9);
  for (let c = 0; c < 3; c++) for (let i = 0; i < 3; i++) {
    r[3 * c + i] = a[i] * b[3 * c] + a[3 + i] * b[3 * c + 1] + a[6 + i] * b[3 * c + 2];
  }
  return r;
};
const rotX = (a) => [1, 0, 0, 0, Math.cos(a), Math.sin(a), 0, -Math.sin(a), Math.cos(a)];
const rotZ = (a) => [Math.cos(a), Math.sin(a), 0, -Math.sin(a), Math.cos(a), 0, 0, 0, 1];

export class MeshViewer {
  /** Throws when the browser has no usable WebGL. */
  constructor(canvas, { onAxes } = {}) {
    this.canvas = canvas;
    this.onAxes = onAxes; // called with the 3x3 view rotation after each frame (axis triad)
    const opts = { antialias: true, preserveDrawingBuffer: true };
    const gl = canvas.getContext('webgl2', opts) || canvas.getContext('webgl', opts) ||
      canvas.getContext('experimental-webgl', opts);
    if (!gl) throw new Error('WebGL is not available in this browser');
    this.gl = gl;
    this.program = this._link(VERTEX, FRAGMENT);
    this.loc = {};
    for (const name of ['u_mvp', 'u_rot', 'u_mode', 'u_clip', 'u_clipOn', 'u_colour', 'u_roi',
      'u_rest', 'u_inverted', 'u_ramp', 'u_alpha']) {
      this.loc[name] = gl.getUniformLocation(this.program, name);
    }
    this.buffer = gl.createBuffer();
    this.mode = 'region';
    this.showWorst = true;
    this.mesh = null;
    this._input();
    canvas.addEventListener('webglcontextlost', (e) => { e.preventDefault(); this.lost = true; });
    new ResizeObserver(() => this.redraw()).observe(canvas);
  }

  _link(vs, fs) {
    const gl = this.gl, program = gl.createProgram();
    for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
      const s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      gl.attachShader(program, s);
    }
    gl.bindAttribLocation(program, 0, 'a_pos');
    gl.bindAttribLocation(program, 1, 'a_nrm');
    gl.bindAttribLocation(program, 2, 'a_attr');
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(program));
    return program;
  }

  /** Shows a parsed preview. The camera is kept unless `reframe` (first mesh, reset). */
  setPreview(preview, reframe = !this.mesh) {
    const { header, positions, triangles, quality, region } = preview;
    const T = triangles.length / 3;
    const data = new Float32Array(T * 3 * FLOATS);
    for (let t = 0; t < T; t++) {
      const a = 3 * triangles[3 * t], b = 3 * triangles[3 * t + 1], c = 3 * triangles[3 * t + 2];
      const ux = positions[b] - positions[a], uy = positions[b + 1] - positions[a + 1],
        uz = positions[b + 2] - positions[a + 2];
      const vx = positions[c] - positions[a], vy = positions[c + 1] - positions[a + 1],
        vz = positions[c + 2] - positions[a + 2];
      let nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      const len = Math.hypot(nx, ny, nz) || 1;
      nx /= len; ny /= len; nz /= len;
      for (let k = 0; k < 3; k++) {
        const p = [a, b, c][k], o = (3 * t + k) * FLOATS;
        data[o] = positions[p]; data[o + 1] = positions[p + 1]; data[o + 2] = positions[p + 2];
        data[o + 3] = nx; data[o + 4] = ny; data[o + 5] = nz;
        data[o + 6] = quality[t]; data[o + 7] = region[t];
      }
    }
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffer);
    gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
    const B = header.boundary_triangles, W = header.worst_triangles, C = header.clip_triangles || 0;
    this.mesh = { header, B, W, C };
    const [lo, hi] = header.bounds;
    this.centre = lo.map((v, i) => (v + hi[i]) / 2);
    this.radius = Math.max(Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2, 1e-9);
    if (reframe || !this.camera) this.resetView();
    else this.redraw();
  }

  resetView() {
    this.camera = { yaw: -0.6, pitch: 0.35, dist: this.radius / Math.sin(FOV / 2) * 0.95,
      target: [...this.centre] };
    this.redraw();
  }
  /** Turns the camera to look obliquely at the side of the model facing +axis (the clip's cut face). */
  viewFrom(axis) {
    if (!this.camera) return;
    const c = this.camera;
    if (axis === 'x') Object.assign(c, { yaw: -Math.PI / 2 + 0.5, pitch: 0.35 });
    else if (axis === 'y') Object.assign(c, { yaw: Math.PI + 0.5, pitch: 0.35 });
    else if (axis === 'z') Object.assign(c, { yaw: -0.6, pitch: 1.1 });
    this.redraw();
  }
  setMode(mode) { this.mode = mode; this.redraw(); }
  setShowWorst(on) { this.showWorst = on; this.redraw(); }

  /** Schedules one frame; input events coalesce into it. */
  redraw() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => { this.pending = false; this.draw(); });
  }

  _rotation() {
    // Model z is up on screen; yaw turns about model z, pitch tilts towards the viewer.
    const c = this.camera;
    return mul3(rotX(c.pitch - Math.PI / 2), rotZ(c.yaw));
  }

  draw() {
    const gl = this.gl, canvas = this.canvas;
    if (this.lost) return;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth * dpr)),
      h = Math.max(1, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    gl.viewport(0, 0, w, h);
    gl.clearColor(...COLOURS.background, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    if (!this.mesh) return;

    const cam = this.camera, R = this._rotation();
    const near = Math.max(cam.dist - 1.5 * this.radius, cam.dist * 0.01),
      far = cam.dist + 1.5 * this.radius;
    const f = 1 / Math.tan(FOV / 2), aspect = w / h;
    // MVP = projection * translate(0,0,-dist) * R * translate(-target), column-major.
    const t = cam.target;
    const tx = -(R[0] * t[0] + R[3] * t[1] + R[6] * t[2]),
      ty = -(R[1] * t[0] + R[4] * t[1] + R[7] * t[2]),
      tz = -(R[2] * t[0] + R[5] * t[1] + R[8] * t[2]) - cam.dist;
    const A = (far + near) / (near - far), Bz = 2 * far * near / (near - far);
    const mvp = new Float32Array([
      f / aspect * R[0], f * R[1], A * R[2], -R[2],
      f / aspect * R[3], f * R[4], A * R[5], -R[5],
      f / aspect * R[6], f * R[7], A * R[8], -R[8],
      f / aspect * tx, f * ty, A * tz + Bz, -tz]);

    gl.useProgram(this.program);
    const L = this.loc;
    gl.uniformMatrix4fv(L.u_mvp, false, mvp);
    gl.uniformMatrix3fv(L.u_rot, false, R);
    gl.uniform3fv(L.u_roi, COLOURS.roi);
    gl.uniform3fv(L.u_rest, COLOURS.rest);
    gl.uniform3fv(L.u_inverted, INVERTED);
    gl.uniform3fv(L.u_ramp, RAMP.flat());
    gl.uniform3fv(L.u_colour, COLOURS.worst);
    const clip = this.mesh.header.clip;
    const axis = clip ? [+(clip.axis === 'x'), +(clip.axis === 'y'), +(clip.axis === 'z')] : [1, 0, 0];
    gl.uniform4f(L.u_clip, ...axis, clip ? clip.at : 0);

    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffer);
    const stride = FLOATS * 4;
    gl.enableVertexAttribArray(0); gl.vertexAttribPointer(0, 3, gl.FLOAT, false, stride, 0);
    gl.enableVertexAttribArray(1); gl.vertexAttribPointer(1, 3, gl.FLOAT, false, stride, 12);
    gl.enableVertexAttribArray(2); gl.vertexAttribPointer(2, 2, gl.FLOAT, false, stride, 24);

    const { B, W, C } = this.mesh;
    gl.enable(gl.DEPTH_TEST);
    gl.depthFunc(gl.LEQUAL);
    gl.disable(gl.BLEND);
    gl.disable(gl.CULL_FACE);
    gl.uniform1i(L.u_mode, this.mode === 'quality' ? 1 : 0);
    gl.uniform1f(L.u_alpha, 1);
    // Boundary: the far side of the clip plane is discarded.
    gl.uniform1i(L.u_clipOn, clip ? 1 : 0);
    gl.drawArrays(gl.TRIANGLES, 0, 3 * B);
    gl.uniform1i(L.u_clipOn, 0);
    if (C) gl.drawArrays(gl.TRIANGLES, 3 * (B + W), 3 * C); // the cut cells, whole
    if (W && this.showWorst) {
      gl.uniform1i(L.u_mode, 2);
      // First a translucent ghost through everything, then the visible parts opaque; the
      // polygon offset keeps worst faces that lie on the boundary from z-fighting with it.
      gl.disable(gl.DEPTH_TEST);
      gl.enable(gl.BLEND);
      gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA);
      gl.uniform1f(L.u_alpha, 0.45);
      gl.drawArrays(gl.TRIANGLES, 3 * B, 3 * W);
      gl.disable(gl.BLEND);
      gl.enable(gl.DEPTH_TEST);
      gl.enable(gl.POLYGON_OFFSET_FILL);
      gl.polygonOffset(-1, -2);
      gl.uniform1f(L.u_alpha, 1);
      gl.drawArrays(gl.TRIANGLES, 3 * B, 3 * W);
      gl.disable(gl.POLYGON_OFFSET_FILL);
    }
    if (this.onAxes) this.onAxes(R);
    if (!canvas.dataset.rendered) canvas.dataset.rendered = '1';
  }

  // Drag rotates, shift-drag or right-drag pans, wheel zooms, double-click resets.
  _input() {
    const canvas = this.canvas;
    let last = null;
    canvas.addEventListener('contextmenu', (e) => e.preventDefault());
    canvas.addEventListener('pointerdown', (e) => {
      if (!this.mesh) return;
      canvas.setPointerCapture(e.pointerId);
      last = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 || e.button === 1 };
    });
    canvas.addEventListener('pointermove', (e) => {
      if (!last) return;
      const dx = e.clientX - last.x, dy = e.clientY - last.y;
      last.x = e.clientX; last.y = e.clientY;
      const cam = this.camera;
      if (last.pan) {
        // Move the target in the view plane, one pixel per pixel at the target's depth.
        const R = this._rotation(), k = 2 * cam.dist * Math.tan(FOV / 2) / canvas.clientHeight;
        for (let i = 0; i < 3; i++) cam.target[i] += (-dx * R[3 * i] + dy * R[3 * i + 1]) * k;
      } else {
        cam.yaw += dx * 0.01;
        cam.pitch = Math.max(-Math.PI / 2, Math.min(Math.PI / 2, cam.pitch + dy * 0.01));
      }
      this.redraw();
    });
    const end = () => { last = null; };
    canvas.addEventListener('pointerup', end);
    canvas.addEventListener('pointercancel', end);
    canvas.addEventListener('wheel', (e) => {
      if (!this.mesh) return;
      e.preventDefault();
      const d = this.camera.dist * Math.exp(e.deltaY * (e.deltaMode ? 0.05 : 0.0015));
      this.camera.dist = Math.min(Math.max(d, this.radius * 0.05), this.radius * 40);
      this.redraw();
    }, { passive: false });
    canvas.addEventListener('dblclick', () => this.mesh && this.resetView());
    // Keyboard: arrows rotate, +/- zoom, 0 resets (the canvas is focusable).
    canvas.addEventListener('keydown', (e) => {
      if (!this.mesh) return;
      const cam = this.camera, step = 0.1;
      const keys = { ArrowLeft: () => { cam.yaw -= step; }, ArrowRight: () => { cam.yaw += step; },
        ArrowUp: () => { cam.pitch = Math.max(-Math.PI / 2, cam.pitch - step); },
        ArrowDown: () => { cam.pitch = Math.min(Math.PI / 2, cam.pitch + step); },
        '+': () => { cam.dist /= 1.15; }, '-': () => { cam.dist *= 1.15; }, 0: () => this.resetView() };
      if (keys[e.key]) { e.preventDefault(); keys[e.key](); this.redraw(); }
    });
  }
}
