// The job page: live status, then the report, the scaled-Jacobian histogram, downloads and
// the 3D preview of a succeeded job. Every API URL carries the page's `access` capability.
import { MeshViewer, parsePreview, qualityRgb, css, COLOURS, RAMP, INVERTED } from '/assets/viewer.js';

const $ = (id) => document.getElementById(id);
const SVG = 'http://www.w3.org/2000/svg';
const TERMINAL = new Set(['succeeded', 'failed', 'cancelled']);
const TYPES = ['hexahedron', 'prism', 'pyramid', 'tetrahedron'];
const FORMATS = [
  ['vtu', 'VTK XML (.vtu)', 'ParaView'], ['vtk', 'legacy VTK (.vtk)', ''],
  ['msh', 'Gmsh 4.1 (.msh)', ''], ['inp', 'Abaqus / CalculiX deck (.inp)', ''],
  ['feb', 'FEBio (.feb)', '']];

const jobId = decodeURIComponent(location.pathname.split('/')[3] || '');
const access = new URLSearchParams(location.search).get('access');
const base = `/v1/jobs/${encodeURIComponent(jobId)}`;

/** An API URL with `params` and the access capability (which EventSource cannot send as a header). */
function api(path, params = {}) {
  const url = new URL(path, location.origin);
  for (const [k, v] of Object.entries(params)) url.searchParams.set(k, v);
  if (access) url.searchParams.set('access', access);
  return url.pathname + url.search;
}
// Without a capability (auth off, or a hand-typed URL) fall back to a token from the index page.
function headers() {
  const token = !access && sessionStorage.getItem('roimesh.token');
  return token ? { Authorization: `Bearer ${token}` } : {};
}
async function getJson(url) {
  const res = await fetch(url, { headers: headers(), cache: 'no-store' });
  if (!res.ok) {
    const error = new Error(await failure(res));
    // Retrying cannot help: a new link comes from the job's JSON (links.view).
    error.final = res.status === 401 || res.status === 403 || res.status === 404;
    throw error;
  }
  return res.json();
}
/** A readable reason for an error response; the signed link expires, so say so on 401/403. */
async function failure(res) {
  let msg = `${res.status} ${res.statusText}`;
  try { const p = await res.json(); msg = `${p.code || res.status}: ${p.detail || p.title || msg}`; } catch (_) { /* not JSON */ }
  if (res.status === 401 || res.status === 403) msg += ' — this page\'s access link may have expired; open the job again from the job list';
  return msg;
}

// ------------------------------------------------------------------ formatting

/** The report writes non-finite numbers as "inf", "-inf", "nan"; missing keys give undefined. */
function num(v) {
  if (typeof v === 'number') return v;
  return { inf: Infinity, '-inf': -Infinity, nan: NaN }[v];
}
const has = (v) => num(v) !== undefined;
const nonFinite = (x) => (Number.isNaN(x) ? 'NaN' : x > 0 ? '∞' : '−∞');
function int(v) { const x = num(v); return x === undefined ? '—' : Number.isFinite(x) ? x.toLocaleString('en') : nonFinite(x); }
function pct(v, digits = 1) {
  const x = num(v);
  if (x === undefined) return '—';
  if (!Number.isFinite(x)) return nonFinite(x);
  const p = x * 100;
  // Small but non-zero fractions keep two significant digits rather than showing 0.0 %.
  return `${p !== 0 && Math.abs(p) < 0.1 ? p.toPrecision(2) : p.toFixed(digits)} %`.replace('-', '−');
}
function fixed(v, digits = 3) { const x = num(v); return x === undefined ? '—' : Number.isFinite(x) ? x.toFixed(digits).replace('-', '−') : nonFinite(x); }
function seconds(v) {
  const s = num(v);
  if (s === undefined) return '—';
  return s < 0.001 ? '< 1 ms' : s < 1 ? `${(s * 1000).toFixed(0)} ms` : s < 120 ? `${s.toFixed(2)} s` : `${(s / 60).toFixed(1)} min`;
}
function time(iso) {
  if (!iso) return '—';
  const d = new Date(iso), p = (n) => String(n).padStart(2, '0');
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}`;
}

/** Makes an element; string children become text (never HTML). */
function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null && v !== false) e.setAttribute(k, v);
  e.append(...children.flat().filter((c) => c !== undefined && c !== null));
  return e;
}
function svg(tag, attrs = {}, text) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

// ------------------------------------------------------------------ header and status

function setStatus(status, error) {
  const badge = $('status');
  badge.textContent = status;
  badge.dataset.status = status;
  badge.className = `badge badge-${status}`;
  document.title = `roimesh job ${jobId.slice(0, 8)} – ${status}`;
  const box = $('error');
  box.hidden = !error;
  if (error) box.replaceChildren(el('strong', {}, error.code || 'error'), ': ', error.message || '');
}
function setProgress(stage, fraction) {
  const f = Math.max(0, Math.min(1, num(fraction) || 0));
  $('progress').value = f;
  $('stage').textContent = `${stage || 'waiting'} · ${Math.round(f * 100)} %`;
}
function renderJob(job) {
  $('job-id').textContent = job.id;
  setStatus(job.status, job.error);
  setProgress(job.progress?.stage ?? (job.status === 'queued' ? 'queued' : null), job.progress?.fraction);
  const since = (a, b) => (a && b ? ` (after ${seconds((Date.parse(b) - Date.parse(a)) / 1000)})` : '');
  const items = [['Kind', job.kind], ['Created', time(job.created_at)],
    ['Started', time(job.started_at) + since(job.created_at, job.started_at)],
    ['Finished', time(job.finished_at) + since(job.started_at, job.finished_at)],
    ['Attempts', job.attempts ?? '—']];
  $('job-meta').replaceChildren(...items.flatMap(([k, v]) => [el('dt', {}, k), el('dd', {}, String(v))]));
}

// ------------------------------------------------------------------ following the job

let finished = false;
async function finish(job) {
  if (finished) return;
  finished = true;
  renderJob(job);
  if (job.status !== 'succeeded') return;
  $('results').hidden = false;
  renderDownloads(job);
  startViewer(job);
  try {
    const report = await getJson(api(job.links?.report || `${base}/report`));
    renderSummary(report);
    drawHistogram($('sj-histogram'), report.by_type);
  } catch (e) {
    $('summary').replaceChildren(el('p', { class: 'problem' }, `The report could not be loaded: ${e.message}`));
  }
}
function follow(job) {
  if (!window.EventSource) return poll();
  const es = new EventSource(api(job.links?.events || `${base}/events`));
  es.addEventListener('progress', (e) => { const d = JSON.parse(e.data); setProgress(d.stage, d.fraction); });
  es.addEventListener('status', async (e) => {
    const d = JSON.parse(e.data);
    setStatus(d.status, d.error);
    if (d.status === 'succeeded') setProgress('done', 1);
    if (TERMINAL.has(d.status)) {
      es.close();
      try { finish(await getJson(api(base))); } catch (_) { poll(); }
    }
  });
  // The stream ending early or failing (proxy, restart): poll instead of reconnecting.
  es.onerror = () => { es.close(); if (!finished) poll(); };
}
let polling = false;
function poll() {
  if (polling) return;
  polling = true;
  const tick = async () => {
    try {
      const job = await getJson(api(base));
      renderJob(job);
      if (TERMINAL.has(job.status)) return finish(job);
    } catch (e) {
      if (e.final) { $('stage').textContent = e.message; return; }
      $('stage').textContent = `cannot reach the server (${e.message}); retrying`;
    }
    setTimeout(tick, 2000);
  };
  setTimeout(tick, 2000);
}

// ------------------------------------------------------------------ report

function renderSummary(r) {
  const fit = r.fit || {};
  const rows = [];
  const row = (k, ...v) => rows.push(el('tr', {}, el('th', { scope: 'row' }, k), el('td', {}, ...v)));
  if (has(r.nodes)) {
    const budget = has(r.node_budget) ? ` of a budget of ${int(r.node_budget)}` : '';
    const used = has(r.budget_used) ? ` (${pct(r.budget_used)} used)` : '';
    row('Nodes', `${int(r.nodes)}${budget}${used}`);
  }
  if (has(r.elements)) row('Cells', int(r.elements));
  if (has(r.roi_node_share)) row('Nodes in the RoI', pct(r.roi_node_share));
  if (has(fit.hausdorff_relative)) {
    const diag = num(fit.surface_diagonal ?? r.surface?.bbox_diagonal);
    const abs = Number.isFinite(diag) ? ` (${fixed(num(fit.hausdorff_relative) * diag, 2)} model units)` : '';
    row('Hausdorff distance', `${pct(fit.hausdorff_relative, 2)} of the diagonal${abs}`);
  }
  if (has(fit.hausdorff_in_roi_relative)) row('Hausdorff in the RoI', `${pct(fit.hausdorff_in_roi_relative, 2)} of the diagonal`);
  if (has(fit.volume_error)) row('Volume error', pct(fit.volume_error, 2));
  if (has(r.invalid_elements)) {
    const bad = num(r.invalid_elements) > 0;
    row('Invalid cells', el('span', { class: bad ? 'bad' : 'good' }, int(r.invalid_elements)));
  }
  if (typeof fit.targets_met === 'boolean') {
    const t = has(fit.target_min_scaled_jacobian) ? ` (min scaled Jacobian ≥ ${fixed(fit.target_min_scaled_jacobian, 2)})` : '';
    row('Quality targets', el('span', { class: fit.targets_met ? 'good' : 'bad' }, fit.targets_met ? 'met' : 'not met'), t);
  }
  const parts = [el('table', { class: 'kv' }, el('tbody', {}, rows))];

  const types = TYPES.filter((t) => r.by_type?.[t]).concat(Object.keys(r.by_type || {}).filter((t) => !TYPES.includes(t)));
  if (types.length) {
    const body = types.map((t) => {
      const e = r.by_type[t], sj = e.scaled_jacobian || {};
      const minBad = num(sj.min) <= 0 ? 'bad' : undefined;
      return el('tr', {}, el('th', { scope: 'row' }, t), el('td', {}, int(e.count)), el('td', {}, pct(e.volume_fraction)),
        el('td', { class: minBad }, fixed(sj.min)), el('td', {}, fixed(sj.mean)),
        el('td', { class: num(e.invalid) > 0 ? 'bad' : undefined }, int(e.invalid)));
    });
    parts.push(el('table', { class: 'grid-table' },
      el('caption', {}, 'Cells by type'),
      el('thead', {}, el('tr', {}, ['type', 'count', 'volume', 'min SJ', 'mean SJ', 'invalid'].map((h) => el('th', { scope: 'col' }, h)))),
      el('tbody', {}, body)));
  }

  if (Array.isArray(r.stages) && r.stages.length) {
    const total = r.stages.reduce((s, st) => s + (Number.isFinite(num(st.seconds)) ? num(st.seconds) : 0), 0);
    parts.push(el('table', { class: 'grid-table' },
      el('caption', {}, 'Stages'),
      el('thead', {}, el('tr', {}, ['stage', 'nodes', 'cells', 'time'].map((h) => el('th', { scope: 'col' }, h)))),
      el('tbody', {}, r.stages.map((st) => el('tr', {}, el('th', { scope: 'row' }, String(st.name ?? '?')),
        el('td', {}, int(st.nodes)), el('td', {}, int(st.elements)), el('td', {}, seconds(st.seconds))))),
      el('tfoot', {}, el('tr', {}, el('th', { scope: 'row' }, 'total'), el('td'), el('td'), el('td', {}, seconds(total))))));
  }
  $('summary').replaceChildren(...parts);

  const warnings = Array.isArray(r.warnings) ? r.warnings : [];
  $('warnings').replaceChildren(...(warnings.length ? warnings.map((w) => el('li', { class: 'warning' }, String(w)))
    : [el('li', { class: 'none' }, 'none')]));
}

function renderDownloads(job) {
  const mesh = job.links?.mesh || `${base}/mesh`, stem = `roimesh-${jobId}`;
  const links = FORMATS.map(([f, label, note]) => el('li', {},
    el('a', { href: api(mesh, { format: f }), download: `${stem}.${f}`, 'data-format': f }, label), note ? ` — ${note}` : ''));
  links.push(el('li', {}, el('a', { href: api(job.links?.report || `${base}/report`), download: `${stem}-report.json`, 'data-format': 'report' }, 'quality report (.json)')));
  $('downloads').replaceChildren(...links);
}

// ------------------------------------------------------------------ histogram

/** Small multiples, one panel per element type, on a shared log count axis. */
function drawHistogram(box, byType) {
  const panels = TYPES.map((t) => ({ t, e: byType?.[t], bins: byType?.[t]?.scaled_jacobian?.histogram }));
  if (!panels.some((p) => Array.isArray(p.bins))) {
    box.replaceChildren(el('p', { class: 'hint' }, 'This report has no scaled-Jacobian histogram.'));
    return;
  }
  const counts = panels.flatMap((p) => (Array.isArray(p.bins) ? p.bins.map((b) => num(b.count) || 0) : []));
  const decades = Math.max(1, Math.ceil(Math.log10(Math.max(...counts, 1) + 1)));
  const PW = 450, PH = 250, L = 52, R = 12, T = 30, B = 46, pw = PW - L - R, ph = PH - T - B;
  const y = (c) => ph * (1 - Math.log10(1 + c) / Math.log10(1 + 10 ** decades));
  const root = svg('svg', { viewBox: `0 0 ${2 * PW} ${2 * PH}`, role: 'img', 'aria-labelledby': 'sj-title', class: 'hist-svg' });
  root.append(svg('title', { id: 'sj-title' }, 'Histograms of the scaled Jacobian per element type, log count axis'));

  panels.forEach(({ t, e, bins }, i) => {
    const g = svg('g', { transform: `translate(${(i % 2) * PW + L},${Math.floor(i / 2) * PH + T})` });
    root.append(g);
    g.append(svg('text', { x: 0, y: -12, class: 'h-title' }, `${t} — ${int(e?.count ?? 0)} cells`));
    for (let k = 0; k <= decades; k++) {
      const yy = y(k === 0 ? 0 : 10 ** k);
      g.append(svg('line', { x1: 0, x2: pw, y1: yy, y2: yy, class: 'h-grid' }),
        svg('text', { x: -6, y: yy + 4, class: 'h-tick', 'text-anchor': 'end' }, k === 0 ? '0' : int(10 ** k)));
    }
    g.append(svg('text', { x: -40, y: ph / 2, class: 'h-axis', transform: `rotate(-90 -40 ${ph / 2})`, 'text-anchor': 'middle' }, 'cells'));
    g.append(svg('text', { x: pw / 2, y: ph + 40, class: 'h-axis', 'text-anchor': 'middle' }, 'scaled Jacobian'));
    if (!Array.isArray(bins) || !bins.length) {
      g.append(svg('text', { x: pw / 2, y: ph / 2, class: 'h-empty', 'text-anchor': 'middle' },
        e && num(e.count) > 0 ? 'no histogram' : 'no cells of this type'));
      g.append(svg('line', { x1: 0, x2: pw, y1: ph, y2: ph, class: 'h-base' }));
      return;
    }
    // The open bins (−∞, 0] and (1, ∞) stand apart from the regular ones by a gap.
    const lo = bins.map((b) => num(b.from)), hi = bins.map((b) => num(b.to));
    const open = bins.map((_, j) => !Number.isFinite(lo[j]) || !Number.isFinite(hi[j]));
    const gaps = open.filter(Boolean).length * 0.4, slot = pw / (bins.length + gaps);
    let x = 0;
    bins.forEach((b, j) => {
      if (open[j] && j > 0) x += 0.4 * slot;
      const c = num(b.count) || 0, yy = y(c), w = slot * 0.86, cx = x + slot / 2;
      const mid = !Number.isFinite(lo[j]) ? -1 : !Number.isFinite(hi[j]) ? 1 : (lo[j] + hi[j]) / 2;
      const range = open[j] ? (Number.isFinite(hi[j]) ? `≤ ${hi[j]}` : `> ${lo[j]}`) : `(${lo[j]}, ${hi[j]}]`;
      if (c > 0) {
        const bar = svg('rect', { x: x + (slot - w) / 2, y: yy, width: w, height: ph - yy, fill: css(qualityRgb(mid)), class: 'h-bar' });
        bar.append(svg('title', {}, `${t}, scaled Jacobian ${range}: ${int(c)} cells`));
        g.append(bar, svg('text', { x: cx, y: yy - 3, class: mid <= 0 ? 'h-count bad' : 'h-count', 'text-anchor': 'middle' },
          c >= 10000 ? `${Math.round(c / 1000)}k` : String(c)));
      }
      if (open[j]) g.append(svg('text', { x: cx, y: ph + 26, class: 'h-tick', 'text-anchor': 'middle' }, range));
      else {
        const edge = (v) => String(Number(v.toFixed(2)));
        if (j === 0 || open[j - 1]) g.append(svg('text', { x, y: ph + 14, class: 'h-tick', 'text-anchor': 'middle' }, edge(lo[j])));
        g.append(svg('text', { x: x + slot, y: ph + 14, class: 'h-tick', 'text-anchor': 'middle' }, edge(hi[j])));
      }
      x += slot;
    });
    g.append(svg('line', { x1: 0, x2: pw, y1: ph, y2: ph, class: 'h-base' }));
  });
  box.replaceChildren(root);
}

// ------------------------------------------------------------------ 3D view

function legend(mode) {
  const box = $('legend'), items = [];
  const swatch = (rgb, label) => {
    const box = svg('svg', { width: 14, height: 14, class: 'swatch' });
    box.append(svg('rect', { width: 14, height: 14, fill: css(rgb) }));
    return el('span', { class: 'legend-item' }, box, label);
  };
  if (mode === 'quality') {
    const bar = svg('svg', { width: 220, height: 30, class: 'ramp', role: 'img', 'aria-label': 'scaled Jacobian colour scale from 0 (red) to 1 (blue)' });
    const defs = svg('defs'), grad = svg('linearGradient', { id: 'ramp-grad' });
    RAMP.forEach((c, i) => grad.append(svg('stop', { offset: i / (RAMP.length - 1), 'stop-color': css(c) })));
    defs.append(grad);
    bar.append(defs, svg('rect', { x: 10, y: 0, width: 200, height: 14, fill: 'url(#ramp-grad)' }));
    [0, 0.25, 0.5, 0.75, 1].forEach((v) => bar.append(svg('text', { x: 10 + 200 * v, y: 27, 'text-anchor': 'middle', class: 'h-tick' }, String(v))));
    items.push(el('span', { class: 'legend-item' }, 'scaled Jacobian ', bar), swatch(INVERTED, '≤ 0 (inverted)'));
  } else {
    items.push(swatch(COLOURS.roi, 'region of interest'), swatch(COLOURS.rest, 'rest'));
  }
  items.push(swatch(COLOURS.worst, 'worst cells'));
  box.replaceChildren(...items);
}

function axesTriad(R) {
  // Each model axis's direction on screen is its column of the view rotation (y flipped for SVG).
  const box = $('axes');
  const axes = [['x', '#c0392b'], ['y', '#27ae60'], ['z', '#2f6fd0']].map(([n, colour], i) =>
    ({ n, colour, x: R[3 * i] * 26, y: -R[3 * i + 1] * 26, z: R[3 * i + 2] }));
  axes.sort((a, b) => a.z - b.z);
  box.replaceChildren(...axes.flatMap((a) => [
    svg('line', { x1: 0, y1: 0, x2: a.x, y2: a.y, stroke: a.colour, 'stroke-width': 2.5, 'stroke-linecap': 'round' }),
    svg('text', { x: a.x * 1.25, y: a.y * 1.25 + 4, fill: a.colour, 'text-anchor': 'middle', class: 'axis-label' }, a.n)]));
}

function startViewer(job) {
  const canvas = $('viewer'), status = $('viewer-status');
  let viewer;
  try {
    viewer = new MeshViewer(canvas, { onAxes: axesTriad });
  } catch (e) {
    canvas.hidden = true;
    $('viewer-controls').hidden = true;
    $('viewer-help').hidden = true;
    status.textContent = `The 3D view needs WebGL, which this browser does not provide (${e.message}). The summary, histogram and downloads below do not depend on it.`;
    status.classList.add('problem');
    return;
  }
  const previewPath = job.links?.preview || `${base}/preview`;
  let seq = 0, controller = null, unclipped = null, timer = null;
  const axis = $('clip-axis'), fraction = $('clip-fraction');

  async function load() {
    const a = axis.value, f = Number(fraction.value);
    if (a === 'off' && unclipped) return show(unclipped);
    const mine = ++seq;
    if (controller) controller.abort();
    controller = new AbortController();
    status.textContent = 'Loading the preview…';
    try {
      const res = await fetch(api(previewPath, a === 'off' ? {} : { clip: `${a}:${f.toFixed(3)}` }),
        { headers: headers(), signal: controller.signal });
      if (!res.ok) throw new Error(await failure(res));
      const preview = parsePreview(await res.arrayBuffer());
      if (mine !== seq) return; // a newer request has been made meanwhile
      if (a === 'off') unclipped = preview;
      show(preview);
    } catch (e) {
      if (e.name !== 'AbortError' && mine === seq) status.textContent = `The preview could not be loaded: ${e.message}`;
    }
  }
  function show(p) {
    status.textContent = '';
    viewer.setPreview(p);
    const h = p.header, clip = h.clip;
    $('viewer-info').textContent = `${int(h.cells)} cells; ${int(h.boundary_triangles)} boundary triangles; ` +
      `${int(h.worst_cells)} worst cells (min scaled Jacobian ${fixed(h.min_scaled_jacobian)})` +
      (clip ? `; clipped at ${clip.axis} = ${fixed(clip.at, 2)}, ${int(h.clip_triangles)} triangles of cut cells` : '');
  }
  const schedule = () => { clearTimeout(timer); timer = setTimeout(load, 200); };
  $('colour-by').addEventListener('change', (e) => { viewer.setMode(e.target.value); legend(e.target.value); });
  $('show-worst').addEventListener('change', (e) => viewer.setShowWorst(e.target.checked));
  $('reset-view').addEventListener('click', () => viewer.resetView());
  axis.addEventListener('change', () => {
    fraction.disabled = axis.value === 'off';
    viewer.viewFrom(axis.value); // the kept side's cut face looks towards +axis
    schedule();
  });
  fraction.addEventListener('input', () => { $('clip-value').textContent = Number(fraction.value).toFixed(2); schedule(); });
  // Form state survives a reload in some browsers: start from what the controls show.
  viewer.mode = $('colour-by').value;
  viewer.showWorst = $('show-worst').checked;
  fraction.disabled = axis.value === 'off';
  legend(viewer.mode);
  load();
}

// ------------------------------------------------------------------ start

async function main() {
  if (!jobId) return setStatus('unknown', { code: 'bad_request', message: 'No job id in this address.' });
  $('job-id').textContent = jobId;
  let job;
  try {
    job = await getJson(api(base));
  } catch (e) {
    setStatus('unavailable', { code: 'error', message: `The job could not be loaded: ${e.message}` });
    return;
  }
  renderJob(job);
  if (TERMINAL.has(job.status)) finish(job); else follow(job);
}
main();
