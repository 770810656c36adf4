// The index page: the tenant's recent jobs and a form to submit a meshing job.
// The API token (only asked for once the server answers 401) lives in sessionStorage.
const $ = (id) => document.getElementById(id);
const KEY = 'roimesh.token';
const ACTIVE = new Set(['queued', 'running']);

function auth() {
  const token = sessionStorage.getItem(KEY);
  return token ? { Authorization: `Bearer ${token}` } : {};
}
/** The problem details of an error response, or a stand-in built from its status. */
async function problem(res) {
  try {
    const p = await res.json();
    return { code: p.code || String(res.status), detail: p.detail || p.title || res.statusText };
  } catch (_) {
    return { code: String(res.status), detail: res.statusText || 'request failed' };
  }
}
function showProblem(box, { code, detail }) {
  const strong = document.createElement('strong');
  strong.textContent = code;
  box.replaceChildren(strong, `: ${detail}`);
  box.hidden = false;
}
function time(iso) {
  if (!iso) return '—';
  const d = new Date(iso), p = (n) => String(n).padStart(2, '0');
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ${p(d.getHours())}:${p(d.getMinutes())}`;
}
function cell(...children) {
  const td = document.createElement('td');
  td.append(...children);
  return td;
}

// ------------------------------------------------------------------ token

function askToken(reason) {
  $('token-reason').textContent = reason;
  $('token-form').hidden = false;
  $('token').focus();
}
function showTokenState() {
  $('token-state').hidden = !sessionStorage.getItem(KEY);
}
$('token-form').addEventListener('submit', (e) => {
  e.preventDefault();
  const token = $('token').value.trim();
  if (!token) return;
  sessionStorage.setItem(KEY, token);
  $('token').value = '';
  $('token-form').hidden = true;
  showTokenState();
  loadJobs();
});
$('forget-token').addEventListener('click', () => {
  sessionStorage.removeItem(KEY);
  showTokenState();
  loadJobs();
});

// ------------------------------------------------------------------ jobs

let timer = null;
async function loadJobs() {
  clearTimeout(timer);
  const state = $('jobs-state');
  let res;
  try {
    res = await fetch('/v1/jobs?limit=20', { headers: auth(), cache: 'no-store' });
  } catch (e) {
    state.textContent = `The server cannot be reached (${e.message}); retrying.`;
    timer = setTimeout(loadJobs, 5000);
    return;
  }
  if (res.status === 401) {
    $('jobs').hidden = true;
    state.textContent = 'Sign in with a token to see your jobs.';
    askToken(sessionStorage.getItem(KEY) ? 'The stored token was refused; enter another.' : 'This server needs an API token.');
    return;
  }
  if (!res.ok) {
    const p = await problem(res);
    state.textContent = `The jobs could not be listed: ${p.code}: ${p.detail}`;
    return;
  }
  $('token-form').hidden = true;
  showTokenState();
  const { jobs = [] } = await res.json();
  renderJobs(jobs);
  // Keep the list live only while something can still change.
  if (jobs.some((j) => ACTIVE.has(j.status))) timer = setTimeout(loadJobs, 5000);
}

function renderJobs(jobs) {
  $('jobs-state').textContent = jobs.length ? '' : 'No jobs yet.';
  $('jobs-state').hidden = jobs.length > 0;
  $('jobs').hidden = jobs.length === 0;
  $('jobs-body').replaceChildren(...jobs.map((j) => {
    const tr = document.createElement('tr');
    tr.dataset.jobId = j.id;
    const badge = document.createElement('span');
    badge.className = `badge badge-${j.status}`;
    badge.textContent = j.status;
    const bar = document.createElement('progress');
    bar.max = 1;
    bar.value = Number(j.progress?.fraction) || 0;
    const stage = j.status === 'succeeded' ? 'done' : j.progress?.stage || (j.status === 'queued' ? 'waiting' : '');
    bar.setAttribute('aria-label', `${stage} ${Math.round(bar.value * 100)} %`);
    const link = document.createElement('a');
    link.href = j.links?.view || `/v1/jobs/${encodeURIComponent(j.id)}/view`;
    link.textContent = String(j.id).slice(0, 8);
    link.title = j.id;
    const nodes = typeof j.summary?.nodes === 'number' ? j.summary.nodes.toLocaleString('en') : '—';
    const err = j.error ? ` (${j.error.code})` : '';
    tr.append(cell(time(j.created_at)), cell(j.kind), cell(badge, err), cell(bar, ` ${stage}`), cell(nodes), cell(link));
    return tr;
  }));
}

// ------------------------------------------------------------------ submit

$('submit-form').addEventListener('submit', async (e) => {
  e.preventDefault();
  const box = $('submit-error'), button = $('submit'), state = $('submit-state');
  box.hidden = true;
  const file = $('surface').files[0];
  if (!file) return showProblem(box, { code: 'missing_surface', detail: 'Choose a surface or label image file.' });
  const roi = $('roi').value.trim();
  if (roi) {
    try { JSON.parse(roi); } catch (err) {
      return showProblem(box, { code: 'invalid_json', detail: `The region of interest is not valid JSON (${err.message}).` });
    }
  }
  const form = new FormData();
  form.append('surface', file, file.name); // the server takes the format from the file name
  if (roi) form.append('roi', roi);
  form.append('node_budget', $('node_budget').value);

  button.disabled = true;
  state.textContent = `Uploading ${file.name} (${(file.size / 1048576).toFixed(1)} MiB)…`;
  try {
    const res = await fetch('/v1/jobs', { method: 'POST', body: form, headers: auth() });
    if (res.status === 202 || res.status === 200) { // 200: an idempotent replay of the same job
      const job = await res.json();
      state.textContent = 'Submitted; opening the job…';
      location.assign(job.links?.view || `/v1/jobs/${encodeURIComponent(job.id)}/view`);
      return;
    }
    const p = await problem(res);
    showProblem(box, p);
    if (res.status === 401) askToken('The server needs a valid API token to accept jobs.');
  } catch (err) {
    showProblem(box, { code: 'network', detail: `The upload failed: ${err.message}` });
  } finally {
    button.disabled = false;
    if (box.hidden === false) state.textContent = '';
  }
});

showTokenState();
loadJobs();
