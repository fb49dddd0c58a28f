// The flexfence dashboard page: live frames or a recording's, over one WebSocket.
// Frames are pulled one at a time (the next is asked for once one is drawn), so the
// server never sends faster than this page draws.
import * as THREE from "three";
import { OrbitControls } from "/static/vendor/OrbitControls.js";

const $ = (id) => document.getElementById(id);
const state = {
  kind: null, frames: 0, sceneUpdates: 0, index: 0, want: 0, count: 0, playing: false,
  lastSeq: null, review: null, static: null, stages: {},
};
window.flexfence = state; // read by the browser test and handy in the console

// --- operator token: from the URL fragment (#token=...), never sent in a URL -----------
const fragment = new URLSearchParams(location.hash.slice(1));
if (fragment.get("token")) $("token").value = fragment.get("token");

function message(text, ok) {
  const el = $("control-message");
  el.textContent = text;
  el.className = "message " + (ok ? "ok" : "error");
}

async function control(action, body) {
  const headers = { "Content-Type": "application/json" };
  const token = $("token").value.trim();
  if (token) headers["X-Operator-Token"] = token;
  const response = await fetch("/api/" + action, {
    method: "POST", headers, body: JSON.stringify(body || {}),
  });
  const data = await response.json().catch(() => ({ error: response.statusText }));
  if (response.ok) message(data.message, true);
  else message(`${response.status}: ${data.error}`, false);
  return { status: response.status, data };
}
state.control = control;

$("btn-reset").onclick = () => control("reset");
$("btn-mode").onclick = () => control("mode", { mode: $("mode-select").value });
$("btn-background").onclick = async () => {
  $("background-progress").removeAttribute("value");
  await control("background");
  $("background-progress").value = 0;
};
$("btn-calibration").onclick = () => control("calibration");
const jog = (sign) => control("jog", { axis: Number($("jog-axis").value), step_rad: sign * 0.02 });
$("btn-jog-minus").onclick = () => jog(-1);
$("btn-jog-plus").onclick = () => jog(1);

function stageButtons(stages) {
  const box = $("stage-buttons");
  for (const [name, running] of Object.entries(stages)) {
    let b = $("stage-" + name);
    if (!b) {
      b = document.createElement("button");
      b.id = "stage-" + name;
      b.onclick = () => control("stage", { stage: name, running: !state.stages[name] });
      box.appendChild(b);
    }
    b.textContent = `${name}: ${running ? "on" : "off"}`;
    b.className = running ? "" : "off";
  }
  state.stages = stages;
}

// --- camera layers: two images and one canvas drawn from the mask bits and lines ---------
const SCALE = 3; // screen pixels per camera pixel
const BITS = { intrusion: 1, robot: 2, object: 4, silhouette: 8, mismatch: 16, ring_zero: 32, ring_full: 64, outline: 128 };
const layerNames = [...document.querySelectorAll("#layers input")].map((i) => i.dataset.layer);
function layerOn(name) { return $("layer-" + name).checked; }
const cameraData = [];
for (const input of document.querySelectorAll("#layers input")) {
  input.onchange = () => {
    cameraData.forEach((cam, k) => cam && drawCamera(k, cam));
    // an image switched on comes with the next frame; a paused recording's frame again
    if (input.checked && state.kind === "review" && !state.playing) ask();
  };
}

function bytes(b64) {
  const bin = atob(b64);
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

// RGBA of each pixel layer, in drawing order (later ones on top)
const pixelLayers = [
  ["intrusion", BITS.intrusion, [255, 230, 0, 140]],
  ["regions", BITS.object, [255, 0, 0, 170]],
  ["regions", BITS.robot, [0, 200, 0, 170]],
  ["silhouette", BITS.silhouette, [0, 255, 255, 50]],
  ["silhouette", BITS.outline, [0, 255, 255, 255]],
  ["mismatch", BITS.mismatch, [255, 0, 255, 230]],
  ["rings", BITS.ring_zero, [255, 60, 60, 255]],
  ["rings", BITS.ring_full, [60, 255, 60, 255]],
];

function drawCamera(k, cam) {
  let el = $("cam-" + k);
  if (!el) {
    el = document.createElement("div");
    el.className = "camera";
    el.id = "cam-" + k;
    el.innerHTML = `<div class="stack"><img data-layer="amplitude" alt="amplitude">
      <img data-layer="distance" alt="distance"><canvas></canvas></div><div class="caption"></div>`;
    $("cameras").appendChild(el);
  }
  const w = cam.width * SCALE, h = cam.height * SCALE;
  const stack = el.querySelector(".stack");
  stack.style.width = w + "px";
  stack.style.height = h + "px";
  for (const name of ["amplitude", "distance"]) {
    const img = stack.querySelector(`img[data-layer="${name}"]`);
    if (cam.images[name]) img.src = cam.images[name];
    img.width = w;
    img.height = h;
    img.hidden = !layerOn(name);
  }
  // the pixel layers at the camera's resolution, then scaled up without smoothing
  const small = document.createElement("canvas");
  small.width = cam.width;
  small.height = cam.height;
  const sg = small.getContext("2d");
  const image = sg.createImageData(cam.width, cam.height);
  const px = image.data;
  for (const [layer, bit, rgba] of pixelLayers) {
    if (!layerOn(layer)) continue;
    for (let i = 0; i < cam.mask.length; i++) {
      if (cam.mask[i] & bit) {
        const a = rgba[3] / 255, j = 4 * i;
        px[j] = px[j] * (1 - a) + rgba[0] * a;
        px[j + 1] = px[j + 1] * (1 - a) + rgba[1] * a;
        px[j + 2] = px[j + 2] * (1 - a) + rgba[2] * a;
        px[j + 3] = Math.max(px[j + 3], rgba[3]);
      }
    }
  }
  sg.putImageData(image, 0, 0);
  const canvas = stack.querySelector("canvas");
  canvas.width = w;
  canvas.height = h;
  const g = canvas.getContext("2d");
  g.imageSmoothingEnabled = false;
  g.drawImage(small, 0, 0, w, h);
  const xy = ([r, c]) => [(c + 0.5) * SCALE, (r + 0.5) * SCALE];
  function polyline(points, color, closed) {
    g.strokeStyle = color;
    g.lineWidth = 2;
    g.beginPath();
    points.forEach((p, i) => { const [x, y] = xy(p); if (i) g.lineTo(x, y); else g.moveTo(x, y); });
    if (closed) g.closePath();
    g.stroke();
  }
  if (layerOn("borderline") && cam.borderline) polyline(cam.borderline, "#ff8c00", true);
  if (layerOn("path") && cam.path && cam.path.length) {
    polyline(cam.path, "#2196f3", false);
    const [x, y] = xy(cam.path[cam.path.length - 1]);
    g.beginPath(); g.arc(x, y, 6, 0, 2 * Math.PI); g.stroke();
    if (cam.subgoal) {
      const [sx, sy] = xy(cam.subgoal);
      g.strokeStyle = "#ffffff";
      g.beginPath(); g.moveTo(sx - 6, sy); g.lineTo(sx + 6, sy); g.moveTo(sx, sy - 6); g.lineTo(sx, sy + 6); g.stroke();
    }
  }
  const notes = Object.entries(cam.notes).map(([k2, v]) => `${k2}: ${v}`).join("; ");
  el.querySelector(".caption").textContent = `${cam.id}${notes ? " - " + notes : ""}`;
}

function drawCameras(cameras) {
  cameras.forEach((cam, k) => {
    cam.mask = bytes(cam.mask);
    // an image not asked for keeps the last one shown
    const old = cameraData[k];
    if (old) for (const name of ["amplitude", "distance"]) if (!cam.images[name]) cam.images[name] = old.images[name];
    cameraData[k] = cam;
    drawCamera(k, cam);
  });
}

// --- 3-D view (robot base frame, z up) -------------------------------------------------
const container = $("scene");
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
container.appendChild(renderer.domElement);
const scene3 = new THREE.Scene();
const camera3 = new THREE.PerspectiveCamera(50, 1, 0.05, 100);
camera3.up.set(0, 0, 1);
camera3.position.set(4.5, -4.5, 4.0);
const orbit = new OrbitControls(camera3, renderer.domElement);
orbit.target.set(0, 0, 0.6);
orbit.update();
scene3.add(new THREE.AmbientLight(0xffffff, 0.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.2);
sun.position.set(3, -2, 6);
scene3.add(sun);
const grid = new THREE.GridHelper(8, 16, 0x555555, 0x333333);
grid.rotation.x = Math.PI / 2;
scene3.add(grid);
scene3.add(new THREE.AxesHelper(0.5));

const groups = {};
for (const name of ["points", "objects", "robot", "separation", "unmonitored", "monitored", "zones", "path"]) {
  groups[name] = new THREE.Group();
  scene3.add(groups[name]);
}
for (const input of document.querySelectorAll("#scene-layers input")) {
  groups[input.dataset.scene].visible = input.checked;
  input.onchange = () => { groups[input.dataset.scene].visible = input.checked; render(); };
}

function floats(b64) {
  if (!b64) return new Float32Array(0);
  const bin = atob(b64);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Float32Array(bytes.buffer);
}
function clear(group) {
  for (const child of [...group.children]) {
    group.remove(child);
    child.geometry?.dispose();
  }
}
function pointsOf(array, color, size, opacity = 1) {
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.BufferAttribute(array, 3));
  const m = new THREE.PointsMaterial({ color, size, sizeAttenuation: true, transparent: opacity < 1, opacity });
  return new THREE.Points(g, m);
}
function line(points, color) {
  const g = new THREE.BufferGeometry().setFromPoints(points.map((p) => new THREE.Vector3(...p)));
  return new THREE.Line(g, new THREE.LineBasicMaterial({ color }));
}
const cameraColours = [0x8ab4f8, 0xf6c26b, 0x81c995, 0xd7aefb];
const robotMaterial = new THREE.MeshStandardMaterial({ color: 0x4caf50, transparent: true, opacity: 0.75 });

function resize() {
  const w = container.clientWidth, h = container.clientHeight;
  renderer.setSize(w, h, false); // the canvas's CSS size stays the container's
  camera3.aspect = w / h;
  camera3.updateProjectionMatrix();
}
// Drawn when something changed (a frame, the view moved), not 60 times a second.
let renderQueued = false;
function render() {
  if (renderQueued) return;
  renderQueued = true;
  requestAnimationFrame(() => { renderQueued = false; renderer.render(scene3, camera3); });
}
orbit.addEventListener("change", render);
window.addEventListener("resize", () => { resize(); render(); });
resize();
render();

function drawStatic(st) {
  clear(groups.zones);
  const z = st.zones;
  // each field: a ring on the floor and one at the top, joined by a few verticals
  for (const [r, color] of [[z.protective_m, 0xe53935], [z.warning_m, 0xffb300]]) {
    const material = new THREE.LineBasicMaterial({ color, transparent: true, opacity: 0.6 });
    const ring = [];
    for (let i = 0; i <= 64; i++) { const a = (2 * Math.PI * i) / 64; ring.push([r * Math.cos(a), r * Math.sin(a)]); }
    for (const h of [0, z.height_m]) groups.zones.add(line(ring.map(([x, y]) => [x, y, h]), color));
    const verticals = [];
    for (let i = 0; i < 8; i++) {
      const a = (2 * Math.PI * i) / 8;
      verticals.push(new THREE.Vector3(r * Math.cos(a), r * Math.sin(a), 0), new THREE.Vector3(r * Math.cos(a), r * Math.sin(a), z.height_m));
    }
    groups.zones.add(new THREE.LineSegments(new THREE.BufferGeometry().setFromPoints(verticals), material));
  }
  for (const cam of st.cameras) {
    const m = new THREE.Mesh(new THREE.SphereGeometry(0.06), new THREE.MeshBasicMaterial({ color: 0xffffff }));
    m.position.set(...cam.origin);
    groups.zones.add(m);
  }
  clear(groups.unmonitored);
  clear(groups.monitored);
  if (st.voxel_m) {
    const box = new THREE.BoxGeometry(st.voxel_m, st.voxel_m, st.voxel_m);
    for (const [key, color, opacity] of [["unmonitored", 0xff9800, 0.12], ["reachable", 0xe53935, 0.35]]) {
      const c = floats(st[key]);
      const n = c.length / 3;
      if (!n) continue;
      const mesh = new THREE.InstancedMesh(box, new THREE.MeshBasicMaterial({ color, transparent: true, opacity, depthWrite: false }), n);
      const m = new THREE.Matrix4();
      for (let i = 0; i < n; i++) mesh.setMatrixAt(i, m.makeTranslation(c[3 * i], c[3 * i + 1], c[3 * i + 2]));
      groups.unmonitored.add(mesh);
    }
    groups.monitored.add(pointsOf(floats(st.monitored_shell), 0x43a047, st.voxel_m * 0.6, 0.5));
  }
  render();
}

function drawScene(s) {
  clear(groups.points);
  s.cameras.forEach((cam, k) => groups.points.add(pointsOf(floats(cam.points), cameraColours[k % 4], 0.02, 0.8)));
  clear(groups.objects);
  groups.objects.add(pointsOf(floats(s.objects), 0xff1744, 0.05));
  clear(groups.robot);
  const up = new THREE.Vector3(0, 1, 0);
  for (const c of s.capsules) {
    const a = new THREE.Vector3(...c.a), b = new THREE.Vector3(...c.b);
    const length = a.distanceTo(b);
    const mesh = new THREE.Mesh(new THREE.CapsuleGeometry(c.r, length, 6, 16), robotMaterial);
    mesh.position.copy(a).add(b).multiplyScalar(0.5);
    if (length > 1e-6) mesh.quaternion.setFromUnitVectors(up, b.clone().sub(a).normalize());
    groups.robot.add(mesh);
  }
  clear(groups.separation);
  if (s.separation) groups.separation.add(line([s.separation.a, s.separation.b], 0xffeb3b));
  clear(groups.path);
  if (s.path) groups.path.add(line(s.path, 0x42a5f5));
  if (s.subgoal) {
    const m = new THREE.Mesh(new THREE.SphereGeometry(0.04), new THREE.MeshBasicMaterial({ color: 0xffffff }));
    m.position.set(...s.subgoal);
    groups.path.add(m);
  }
  const fmt = (v) => (v === null || v === undefined ? "-" : `${v.toFixed(3)} m`);
  $("scene-label").textContent = `separation ${fmt(s.separation_m)} | required ${fmt(s.required_m)}`;
  state.capsules = groups.robot.children.length;
  state.points = groups.points.children.reduce((n, p) => n + p.geometry.attributes.position.count, 0);
  state.sceneUpdates += 1;
  render();
}

// --- status ---------------------------------------------------------------------------
const pct = (f) => (f === null || f === undefined ? "-" : `${Math.round(f * 100)}%`);
function ms(d) {
  return d && d.count ? `median ${d.median.toFixed(1)} / p99 ${d.p99.toFixed(1)} ms (${d.count})` : "no samples";
}
function drawStatus(st, sc) {
  $("st-mode").textContent = st.mode;
  $("st-speed").textContent = `${pct(st.speed_fraction)} (${st.command_reason || "-"})`;
  $("st-stop").textContent = st.stop_reason || "none";
  $("st-latch").textContent = st.latched ? `LATCHED: ${st.latch_reason}` : "clear";
  const sep = sc && sc.separation_m !== null ? `${sc.separation_m.toFixed(3)} m` : "-";
  const req = sc && sc.required_m !== null ? `${sc.required_m.toFixed(3)} m` : "-";
  $("st-separation").textContent = `${sep} (required ${req})`;
  $("st-fps").textContent = st.fps !== undefined && st.fps !== null ? st.fps.toFixed(1) : "-";
  $("st-stages").textContent = st.stage_ms
    ? Object.entries(st.stage_ms).map(([k, d]) => `${k}: ${ms(d)}`).join("; ") : "-";
  $("st-goals").textContent = st.goal_count
    ? `${st.goals_reached} reached, goal ${st.goal_index + 1} of ${st.goal_count}` : "-";
  const banner = $("banner");
  banner.textContent = st.stop_reason ? `STOP: ${st.stop_reason}` : `running at ${pct(st.speed_fraction)}`;
  banner.className = "banner" + (st.stop_reason ? " stop" : "");
  if (st.stages) stageButtons(st.stages);
  drawReaction(st.reaction_samples_ms || [], st.reaction_ms);
  const log = $("log");
  log.innerHTML = "";
  for (const e of (st.events || []).slice().reverse()) {
    const li = document.createElement("li");
    li.className = e.level;
    li.textContent = `${e.t_s.toFixed(2)} ${e.kind}: ${e.text}`;
    log.appendChild(li);
  }
}
function drawReaction(samples, summary) {
  const c = $("reaction"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  $("reaction-text").textContent = summary ? ms(summary) : "recorded runs carry no reaction times";
  if (!samples.length) return;
  const top = Math.max(10, Math.ceil(Math.max(...samples)));
  const bins = new Array(top).fill(0);
  for (const v of samples) bins[Math.min(top - 1, Math.floor(v))] += 1;
  const peak = Math.max(...bins), w = c.width / top;
  g.fillStyle = "#8ab4f8";
  bins.forEach((n, i) => { const h = (n / peak) * (c.height - 14); g.fillRect(i * w, c.height - 12 - h, w - 1, h); });
  g.fillStyle = "#9aa0a6";
  g.fillText("0 ms", 0, c.height - 1);
  g.fillText(`${top} ms`, c.width - 34, c.height - 1);
}

// --- review ----------------------------------------------------------------------------
function drawTimeline(review) {
  $("review").hidden = false;
  $("review-file").textContent = review.file;
  const bar = $("timeline");
  const span = Math.max(review.duration_s, 1e-6);
  for (const m of review.marks) {
    const el = document.createElement("div");
    el.className = "mark " + m.kind;
    el.style.left = `${(100 * m.t_s) / span}%`;
    el.title = `${m.t_s.toFixed(2)} s ${m.key}: ${m.text}`;
    el.onclick = (ev) => { ev.stopPropagation(); go(m.index); };
    bar.appendChild(el);
  }
  bar.onclick = (ev) => {
    const t = ((ev.clientX - bar.getBoundingClientRect().left) / bar.clientWidth) * span;
    let k = 0;
    while (k + 1 < review.times_s.length && review.times_s[k + 1] <= t) k += 1;
    go(k);
  };
}
// state.index: the frame shown; state.want: the frame asked for (clicks may run ahead)
function go(k) {
  state.want = Math.max(0, Math.min(state.count - 1, k));
  ask();
}
function pause() {
  if (state.playing) state.want = state.index; // the next frame of the play is not wanted
  state.playing = false;
  $("btn-play").textContent = "play";
}
$("btn-play").onclick = () => {
  if (state.playing) { pause(); return; }
  state.playing = true;
  $("btn-play").textContent = "pause";
  go(state.index >= state.count - 1 ? 0 : state.index + 1);
};
$("btn-next").onclick = () => { pause(); go(state.want + 1); };
$("btn-prev").onclick = () => { pause(); go(state.want - 1); };

// --- the socket --------------------------------------------------------------------------
let socket = null, busy = false;
function ask() {
  if (!socket || socket.readyState !== WebSocket.OPEN || busy) return;
  busy = true;
  const layers = layerNames.filter(layerOn);
  const request = { want: "frame", layers };
  if (state.kind === "review") request.index = state.want;
  socket.send(JSON.stringify(request));
}
function connect() {
  socket = new WebSocket(`ws://${location.host}/ws`);
  socket.onopen = () => { $("connection").textContent = "connected"; };
  socket.onclose = () => {
    $("connection").textContent = "disconnected: retrying";
    busy = false;
    setTimeout(connect, 1000);
  };
  socket.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "static" && msg.starting) {
      $("banner").textContent = "the fence is starting";
      socket.close(); // connects again in a second
      return;
    }
    if (msg.type === "static") {
      state.kind = msg.kind;
      state.static = msg;
      $("source-kind").textContent = msg.kind === "review" ? "recording" : "live";
      drawStatic(msg);
      if (msg.review) { state.review = msg.review; state.count = msg.review.frames; drawTimeline(msg.review); }
      busy = false;
      ask();
      return;
    }
    busy = false;
    if (msg.type === "waiting") { setTimeout(ask, 200); return; }
    drawCameras(msg.cameras);
    drawScene(msg.scene);
    drawStatus(msg.status, msg.scene);
    state.frames += 1;
    state.lastSeq = msg.seq;
    if (state.kind === "review") {
      state.index = msg.index;
      $("frame-index").textContent = `frame ${msg.index + 1} of ${state.count}, t ${msg.status.t_s.toFixed(2)} s`;
      const span = Math.max(state.review.duration_s, 1e-6);
      $("timeline-cursor").style.left = `${(100 * msg.status.t_s) / span}%`;
      if (state.want !== state.index) ask(); // a click came while this frame was on its way
      else if (state.playing) {
        if (state.index < state.count - 1) { state.want = state.index + 1; setTimeout(ask, 100); }
        else pause();
      }
    } else {
      requestAnimationFrame(ask);
    }
  };
}
connect();
