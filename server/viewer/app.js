// The reference frontend: only the public API, with the key kept in sessionStorage.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

const $ = (id) => document.getElementById(id);
const KEY = 'autorecon.key';
let watching = null;
let viewer = null;

function key() { return sessionStorage.getItem(KEY) || ''; }

async function api(path, init = {}) {
  const headers = new Headers(init.headers || {});
  headers.set('Authorization', `Bearer ${key()}`);
  const response = await fetch(path, { ...init, headers });
  if (!response.ok) {
    let message = `${response.status}`;
    try { const body = await response.json(); message = `${body.error.code}: ${body.error.message}`; } catch (_) {}
    throw new Error(message);
  }
  return response;
}

function showKeyState(text) { $('key-state').textContent = text; }

$('key-form').addEventListener('submit', (event) => {
  event.preventDefault();
  sessionStorage.setItem(KEY, $('key').value.trim());
  $('key').value = '';
  refreshJobs();
});

async function refreshJobs() {
  if (!key()) { showKeyState('paste an API key to start'); return; }
  try {
    const list = await (await api('/v1/jobs?limit=50')).json();
    showKeyState(`key in use (${list.jobs.length} jobs)`);
    const ul = $('jobs');
    ul.replaceChildren(...list.jobs.map((job) => {
      const li = document.createElement('li');
      li.dataset.id = job.id;
      li.classList.toggle('selected', watching?.id === job.id);
      const when = new Date(job.created_at).toLocaleString();
      li.innerHTML = `<span><code></code><br><span class="muted"></span></span><span class="state ${job.state}">${job.state}</span>`;
      li.querySelector('code').textContent = job.id.slice(0, 13);
      li.querySelector('.muted').textContent = when;
      li.addEventListener('click', () => openJob(job.id));
      return li;
    }));
  } catch (err) {
    showKeyState(`cannot list jobs: ${err.message}`);
  }
}
$('refresh').addEventListener('click', refreshJobs);

$('upload-form').addEventListener('submit', (event) => {
  event.preventDefault();
  const file = $('video').files[0];
  if (!file) { $('upload-state').textContent = 'choose a video first'; return; }
  let options;
  try {
    const extra = $('extra-options').value.trim();
    options = extra ? JSON.parse(extra) : {};
  } catch (err) {
    $('upload-state').textContent = `more options: not valid JSON (${err.message})`;
    return;
  }
  if (typeof options !== 'object' || options === null || Array.isArray(options)) {
    $('upload-state').textContent = 'more options: give a JSON object, such as {"iterations": 1000}';
    return;
  }
  options.preset = $('preset').value;
  const height = parseFloat($('height').value);
  if (height > 0) options.scale = { height_m: height };
  const form = new FormData();
  form.append('options', JSON.stringify(options));
  form.append('video', file);
  const xhr = new XMLHttpRequest();
  const bar = $('upload-progress');
  bar.hidden = false; bar.value = 0;
  xhr.upload.addEventListener('progress', (e) => { if (e.lengthComputable) bar.value = e.loaded / e.total; });
  xhr.addEventListener('load', () => {
    let body = {};
    try { body = JSON.parse(xhr.responseText); } catch (_) {}
    if (xhr.status === 201) {
      bar.value = 1;
      $('upload-state').textContent = `job ${body.id} created`;
      refreshJobs();
      openJob(body.id);
    } else {
      $('upload-state').textContent = body.error ? `${body.error.code}: ${body.error.message}` : `upload failed (${xhr.status})`;
    }
  });
  xhr.addEventListener('error', () => { $('upload-state').textContent = 'upload failed: network error'; });
  xhr.open('POST', '/v1/jobs');
  xhr.setRequestHeader('Authorization', `Bearer ${key()}`);
  xhr.setRequestHeader('Idempotency-Key', crypto.randomUUID());
  xhr.send(form);
  $('upload-state').textContent = 'uploading';
});

function showJob(job) {
  $('job').hidden = false;
  $('job-title').textContent = `Job ${job.id}`;
  const state = $('job-state');
  state.textContent = job.state; state.className = `state ${job.state}`;
  $('job-stage').textContent = job.stage ? `stage ${job.stage}` : '';
  $('job-progress').value = job.progress;
  $('job-message').textContent = job.message;
  $('job-error').hidden = !job.error;
  $('job-error').textContent = job.error ? `${job.error.code}: ${job.error.message}` : '';
  document.body.dataset.jobState = job.state;
  const listed = document.querySelector(`#jobs li[data-id="${job.id}"] .state`);
  if (listed) { listed.textContent = job.state; listed.className = `state ${job.state}`; }
}

// Server-Sent Events over fetch, since EventSource cannot send the Authorization header.
async function follow(id, controller) {
  let lastId = null;
  while (!controller.signal.aborted) {
    try {
      const headers = lastId ? { 'Last-Event-ID': lastId } : {};
      const response = await api(`/v1/jobs/${id}/events`, { headers, signal: controller.signal });
      const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
      let buffer = '';
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += value;
        let end;
        while ((end = buffer.indexOf('\n\n')) >= 0) {
          const block = buffer.slice(0, end); buffer = buffer.slice(end + 2);
          const field = (name) => block.split('\n').filter((l) => l.startsWith(`${name}:`)).map((l) => l.slice(name.length + 1).trim()).join('\n');
          const event = field('event');
          if (!event) continue;
          lastId = field('id') || lastId;
          if (event === 'gone') { $('job-message').textContent = 'the job was deleted'; return; }
          if (event !== 'job' && event !== 'end') continue;
          const job = JSON.parse(field('data'));
          showJob(job);
          if (event === 'end') { await showResult(job); refreshJobs(); return; }
        }
      }
    } catch (err) {
      if (controller.signal.aborted) return;
      $('job-message').textContent = `reconnecting: ${err.message}`;
    }
    await new Promise((r) => setTimeout(r, 2000));
  }
}

async function openJob(id) {
  if (watching) watching.controller.abort();
  const controller = new AbortController();
  watching = { id, controller };
  $('result').hidden = true;
  document.querySelectorAll('#jobs li').forEach((li) => li.classList.toggle('selected', li.dataset.id === id));
  try {
    showJob(await (await api(`/v1/jobs/${id}`)).json());
  } catch (err) {
    $('job-message').textContent = err.message;
    return;
  }
  follow(id, controller);
}

function artifactUrl(job, name) {
  return job.artifacts.find((a) => a.name === name)?.url;
}

async function showResult(job) {
  const downloads = $('downloads');
  downloads.replaceChildren(...job.artifacts.filter((a) => !a.name.startsWith('frames/') && !a.name.startsWith('masks/')).map((a) => {
    const li = document.createElement('li');
    const link = document.createElement('a');
    link.href = a.url; link.textContent = a.name; link.download = a.name.split('/').pop();
    li.append(link, ` (${Math.max(1, Math.round(a.size / 1024))} KiB)`);
    return li;
  }));
  if (job.state !== 'succeeded') return;
  $('result').hidden = false;
  showMasks(job);
  await showModel(job);
}

function showMasks(job) {
  const masks = job.artifacts.filter((a) => /^masks\/\d+\.png$/.test(a.name)).sort((a, b) => a.name.localeCompare(b.name));
  const scrub = $('mask-scrub');
  scrub.max = Math.max(0, masks.length - 1);
  const show = () => {
    const mask = masks[Number(scrub.value)];
    if (!mask) return;
    const frame = artifactUrl(job, mask.name.replace('masks/', 'frames/'));
    if (frame) $('frame-image').src = frame;
    $('mask-image').src = mask.url;
    $('mask-label').textContent = `${mask.name} (${Number(scrub.value) + 1} of ${masks.length})`;
  };
  scrub.oninput = show;
  scrub.value = 0;
  show();
}

function makeViewer() {
  const element = $('viewport');
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio);
  renderer.setSize(element.clientWidth, element.clientHeight);
  element.replaceChildren(renderer.domElement);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xdde2e8);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x8d8d8d, 2.5));
  const sun = new THREE.DirectionalLight(0xffffff, 1.5);
  sun.position.set(3, 5, 2);
  scene.add(sun);
  const camera = new THREE.PerspectiveCamera(45, element.clientWidth / element.clientHeight, 0.001, 1000);
  const controls = new OrbitControls(camera, renderer.domElement);
  const render = () => renderer.render(scene, camera);
  controls.addEventListener('change', render);
  new ResizeObserver(() => {
    renderer.setSize(element.clientWidth, element.clientHeight);
    camera.aspect = element.clientWidth / element.clientHeight;
    camera.updateProjectionMatrix();
    render();
  }).observe(element);
  return { renderer, scene, camera, controls, render, objects: [] };
}

// box.json is in the object frame (z up); mesh.glb stands y-up on the box's footprint, its
// sides along x and z: the box is axis-aligned there, its bottom on the ground.
function boxHelper(box) {
  const [hx, hy, hz] = box.half_extents;
  const geometry = new THREE.BoxGeometry(2 * hx, 2 * hz, 2 * hy);
  const lines = new THREE.LineSegments(new THREE.EdgesGeometry(geometry), new THREE.LineBasicMaterial({ color: 0xd9480f }));
  lines.position.set(0, box.center[2], 0);
  return lines;
}

async function showModel(job) {
  viewer ??= makeViewer();
  for (const object of viewer.objects) viewer.scene.remove(object);
  viewer.objects = [];
  $('model-state').textContent = 'loading model';
  const meshUrl = artifactUrl(job, 'mesh.glb');
  const boxUrl = artifactUrl(job, 'box.json');
  try {
    const [gltf, box] = await Promise.all([
      new GLTFLoader().loadAsync(meshUrl),
      fetch(boxUrl).then((r) => r.json()),
    ]);
    let triangles = 0;
    gltf.scene.traverse((node) => { if (node.isMesh) triangles += node.geometry.index.count / 3; });
    const outline = boxHelper(box);
    const size = Math.max(...box.half_extents) * 2;
    const ground = new THREE.GridHelper(size * 3, 12, 0x5c6773, 0xa3acb7);
    viewer.objects = [gltf.scene, outline, ground];
    viewer.scene.add(...viewer.objects);
    const toggle = () => {
      outline.visible = $('show-box').checked;
      ground.visible = $('show-ground').checked;
      viewer.render();
    };
    $('show-box').onchange = toggle;
    $('show-ground').onchange = toggle;
    viewer.controls.target.set(0, box.center[2], 0);
    viewer.camera.position.set(size * 1.4, box.center[2] + size * 0.9, size * 1.8);
    viewer.controls.update();
    toggle();
    $('model-state').textContent = `${triangles} triangles`;
    const element = $('viewport');
    element.dataset.triangles = String(triangles);
    element.dataset.loaded = 'true';
  } catch (err) {
    $('model-state').textContent = `cannot show the model: ${err.message}`;
    $('viewport').dataset.loaded = 'error';
  }
}

refreshJobs();
