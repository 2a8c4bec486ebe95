// dcmotion's 3D viewer: plays the first animation of one glTF binary (.glb) with three.js.
//
// viewer.html?glb=X loads X: a file path starting with "/" is fetched through the same
// `file=` route that served this page (Gradio's /gradio_api/file=PATH, so the demo only has to
// name the file), anything else is a URL relative to this page. Every file comes from the
// same server: three.min.js beside this one (tools/vendor_three.sh builds it), then the GLB.
//
// The scene follows the GIF renderer (dcmotion.io.render): metres, Y up, the figure facing
// +Z; the ground y = 0 with a 0.5 m grid; the root's whole path on the ground as a dashed line
// and the part already walked as a darker one. Orbit with the mouse (OrbitControls), play and
// pause with the button or the space bar, scrub with the time slider.
//
// For tests: document.body.dataset.state is "empty", "loading", "ready" or "error", and
// window.dcmotionViewer = {duration (s), fps, frames, time(), setTime(s), play(), pause()}.
import * as THREE from "./three.min.js";

const GRID_STEP_M = 0.5;
const BACKGROUND = 0xf6f6f6;
const GROUND = 0xededed; // render.py's _GROUND_COLOR (0.93 grey)
const GRID = 0xbfbfbf; // _GRID_COLOR (0.75)
const PATH = 0x8c8c8c; // _PATH_COLOR (0.55)
const WALKED = 0x4d4d4d; // the walked part (0.3)

const stage = document.getElementById("stage");
const message = document.getElementById("message");
const playButton = document.getElementById("play");
const slider = document.getElementById("time");
const clock = document.getElementById("clock");

function setState(state, text) {
  document.body.dataset.state = state;
  message.textContent = text || "";
  message.style.display = text ? "block" : "none";
}

function glbUrl() {
  const given = new URLSearchParams(location.search).get("glb");
  if (!given) return null;
  if (given.startsWith("/")) {
    const route = location.href.indexOf("file=");
    if (route >= 0) return location.href.slice(0, route + 5) + encodeURI(given);
  }
  return new URL(given, location.href).href;
}

// -- the scene ----------------------------------------------------------------------------------
const NO_WEBGL = "This browser cannot draw 3D (WebGL is off or has no graphics driver); " +
                 "the GIF and the downloads still work.";
let renderer;
try {
  renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
} catch (err) {
  setState("error", NO_WEBGL);
  throw err;
}
renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
stage.appendChild(renderer.domElement);
let contextLost = false;
renderer.domElement.addEventListener("webglcontextlost", () => {
  contextLost = true;
  setState("error", NO_WEBGL);
});
const scene = new THREE.Scene();
scene.background = new THREE.Color(BACKGROUND);
scene.add(new THREE.HemisphereLight(0xffffff, 0x8a8a8a, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.6);
sun.position.set(2, 4, 3);
scene.add(sun);
const camera = new THREE.PerspectiveCamera(40, 1, 0.05, 200);
camera.position.set(2.5, 1.6, 4.0);
const controls = new THREE.OrbitControls(camera, renderer.domElement);
controls.target.set(0, 0.9, 0);
controls.enableDamping = true;

function resize() {
  const w = Math.max(stage.clientWidth, 1);
  const h = Math.max(stage.clientHeight, 1);
  renderer.setSize(w, h, false);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
}
new ResizeObserver(resize).observe(stage);
resize();

function addGround(center, extent) {
  // a square of whole grid cells around the path, at least 4 m across
  const cells = 2 * Math.ceil((extent / 2 + 1.5) / GRID_STEP_M);
  const size = Math.max(cells, 8) * GRID_STEP_M;
  const ground = new THREE.Mesh(
    new THREE.PlaneGeometry(size, size),
    new THREE.MeshBasicMaterial({ color: GROUND }),
  );
  ground.rotation.x = -Math.PI / 2;
  ground.position.set(center.x, -0.002, center.z);
  scene.add(ground);
  const grid = new THREE.GridHelper(size, Math.round(size / GRID_STEP_M), GRID, GRID);
  grid.position.set(center.x, 0, center.z);
  scene.add(grid);
}

function pathLine(points, color, dashed) {
  const geometry = new THREE.BufferGeometry().setFromPoints(points);
  const material = dashed
    ? new THREE.LineDashedMaterial({ color, dashSize: 0.04, gapSize: 0.04 })
    : new THREE.LineBasicMaterial({ color });
  const line = new THREE.Line(geometry, material);
  if (dashed) line.computeLineDistances();
  scene.add(line);
  return line;
}

// the node that carries the root's translation: the skin's first joint, else the first node
// with a position track
function findRoot(model, clip) {
  let skinned = null;
  model.traverse((o) => {
    if (o.isMesh) o.frustumCulled = false; // skinned bounds are the bind pose's
    if (o.isSkinnedMesh && !skinned) skinned = o;
  });
  if (skinned) {
    const bones = skinned.skeleton.bones;
    return { root: bones.find((b) => !(b.parent && b.parent.isBone)) || bones[0], skinned };
  }
  const track = clip.tracks.find((t) => t.name.endsWith(".position"));
  const name = track ? track.name.slice(0, track.name.lastIndexOf(".")) : null;
  return { root: (name && model.getObjectByName(name)) || model, skinned: null };
}

// -- playback -------------------------------------------------------------------------------------
let mixer = null;
let duration = 0;
let fps = 20;
let playing = false;
let time = 0;
let walked = null;
let frames = 0;

function showTime() {
  if (!mixer) return;
  mixer.setTime(time);
  slider.value = String(time);
  clock.textContent = `${time.toFixed(2)} / ${duration.toFixed(2)} s`;
  if (walked) walked.geometry.setDrawRange(0, Math.min(frames, Math.floor(time * fps) + 1));
}

function setPlaying(on) {
  playing = on && mixer !== null;
  playButton.textContent = playing ? "Pause" : "Play";
}

playButton.addEventListener("click", () => setPlaying(!playing));
slider.addEventListener("input", () => {
  setPlaying(false);
  time = Math.min(Math.max(parseFloat(slider.value) || 0, 0), duration);
  showTime();
});
window.addEventListener("keydown", (event) => {
  if (event.code === "Space" && event.target === document.body) {
    event.preventDefault();
    setPlaying(!playing);
  }
});

let last = performance.now();
renderer.setAnimationLoop(() => {
  const now = performance.now();
  const dt = Math.min((now - last) / 1000, 0.1); // seconds; a hidden tab does not jump ahead
  last = now;
  if (playing && duration > 0) {
    time = (time + dt) % duration;
    showTime();
  }
  controls.update();
  renderer.render(scene, camera);
});

window.dcmotionViewer = {
  get duration() { return duration; },
  get fps() { return fps; },
  get frames() { return frames; },
  time: () => time,
  setTime(seconds) { setPlaying(false); time = Math.min(Math.max(seconds, 0), duration); showTime(); },
  play() { setPlaying(true); },
  pause() { setPlaying(false); },
};

// -- loading ------------------------------------------------------------------------------------
function start(gltf) {
  const clip = gltf.animations[0];
  if (!clip) throw new Error("the file has no animation");
  const model = gltf.scene;
  scene.add(model);
  const { root, skinned } = findRoot(model, clip);
  if (!skinned) scene.add(new THREE.SkeletonHelper(model));
  mixer = new THREE.AnimationMixer(model);
  mixer.clipAction(clip).play();
  duration = clip.duration;
  // frames: the longest track's keys (one key per frame, as dcmotion writes them)
  frames = Math.max(...clip.tracks.map((t) => t.times.length));
  // (rounded: key times are float32, so 20 fps reads back as 19.9999995)
  fps = frames > 1 && duration > 0 ? Math.round(((frames - 1) / duration) * 1000) / 1000 : 20;

  // the root's path on the ground, one point per frame
  const points = [];
  const p = new THREE.Vector3();
  for (let i = 0; i < frames; i++) {
    mixer.setTime(Math.min(i / fps, duration));
    root.updateWorldMatrix(true, false);
    root.getWorldPosition(p);
    points.push(new THREE.Vector3(p.x, 0.004, p.z));
  }
  const box = new THREE.Box3().setFromPoints(points);
  const center = box.getCenter(new THREE.Vector3());
  const size = box.getSize(new THREE.Vector3());
  const extent = Math.max(size.x, size.z);
  addGround(center, extent);
  pathLine(points, PATH, true);
  walked = pathLine(points.map((q) => q.clone().setY(0.006)), WALKED, false);

  // a three-quarter front view of the whole path and a standing body (1.8 m)
  const distance = Math.max(extent, 2.0) * 1.1 + 1.8;
  controls.target.set(center.x, 0.9, center.z);
  camera.position.set(center.x + distance * 0.55, 1.5, center.z + distance * 0.85);
  controls.update();

  slider.max = String(duration);
  slider.step = String(1 / fps);
  slider.disabled = false;
  playButton.disabled = false;
  time = 0;
  showTime();
  setPlaying(true);
  if (!contextLost) setState("ready", ""); // a lost context draws nothing: keep saying so
}

const url = glbUrl();
if (url) {
  setState("loading", "Loading the motion…");
  new THREE.GLTFLoader().load(
    url,
    (gltf) => {
      try {
        start(gltf);
      } catch (err) {
        setState("error", `Cannot play this file: ${err.message}`);
      }
    },
    undefined,
    (err) => setState("error", `Cannot load the motion: ${err.message || err}`),
  );
} else {
  setState("empty", "Generate a motion to see it here.");
}
