// Interactive mesh viewers for the browse and study pages (three.js, vendored: see VENDOR.md).
// Every element with class "viewer" and a data-mesh URL gets a canvas; the mesh comes in the
// wire format of meshgpt_data.toolkit.browse.catalog.encode_mesh (uint32 V, uint32 F, float32 V*3,
// uint32 F*3, little-endian). z is up, as in the project's canonical frame. The viewers of one
// page share their camera moves, so side-by-side meshes stay aligned. A checkbox #wireframe
// toggles the triangle edges. When all viewers have drawn, body gets data-viewers-ready.
import * as THREE from './three.bundle.min.js';

function decode(buffer) {
  const head = new Uint32Array(buffer, 0, 2);
  const nv = head[0], nf = head[1];
  const positions = new Float32Array(buffer, 8, nv * 3);
  const indices = new Uint32Array(buffer, 8 + 12 * nv, nf * 3);
  return { positions, indices };
}

function buildObject(mesh) {
  const indexed = new THREE.BufferGeometry();
  indexed.setAttribute('position', new THREE.BufferAttribute(mesh.positions, 3));
  indexed.setIndex(new THREE.BufferAttribute(mesh.indices, 1));
  const flat = indexed.toNonIndexed();   // one normal per triangle: facets show, like the renders
  flat.computeVertexNormals();
  const group = new THREE.Group();
  const solid = new THREE.Mesh(flat, new THREE.MeshStandardMaterial({
    color: 0xb0bec5, metalness: 0.1, roughness: 0.6, flatShading: true,
    side: THREE.DoubleSide, polygonOffset: true, polygonOffsetFactor: 1, polygonOffsetUnits: 1,
  }));
  const wire = new THREE.LineSegments(new THREE.WireframeGeometry(indexed),
    new THREE.LineBasicMaterial({ color: 0x263238 }));
  group.add(solid, wire);
  indexed.computeBoundingBox();
  const box = indexed.boundingBox;
  const centre = new THREE.Vector3(); box.getCenter(centre);
  group.position.sub(centre);
  const size = new THREE.Vector3(); box.getSize(size);
  return { group, wire, radius: Math.max(size.length() / 2, 1e-6) };
}

const viewers = [];
let syncing = false;

function renderAll() { for (const v of viewers) v.renderer.render(v.scene, v.camera); }

async function setUp(element) {
  const width = element.clientWidth || 360, height = element.clientHeight || 360;
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(width, height);
  renderer.setClearColor(0xffffff, 1);
  element.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.add(new THREE.HemisphereLight(0xffffff, 0x607d8b, 2.0));
  const sun = new THREE.DirectionalLight(0xffffff, 2.0);
  sun.position.set(-1, -2, 3);
  scene.add(sun);
  const camera = new THREE.PerspectiveCamera(35, width / height, 0.01, 100);
  camera.up.set(0, 0, 1);
  const response = await fetch(element.dataset.mesh);
  if (!response.ok) throw new Error(`mesh ${response.status}`);
  const built = buildObject(decode(await response.arrayBuffer()));
  scene.add(built.group);
  const distance = built.radius / Math.sin(THREE.MathUtils.degToRad(35 / 2)) * 1.05;
  // azimuth 45 degrees between front (-y) and right (+x), 30 degrees up, like the renders' view 1
  const dir = new THREE.Vector3(Math.sin(Math.PI / 4), -Math.cos(Math.PI / 4), 0)
    .multiplyScalar(Math.cos(Math.PI / 6)).add(new THREE.Vector3(0, 0, Math.sin(Math.PI / 6)));
  camera.position.copy(dir.multiplyScalar(distance));
  camera.lookAt(0, 0, 0);
  const controls = new THREE.OrbitControls(camera, renderer.domElement);
  const viewer = { renderer, scene, camera, controls, wire: built.wire, element };
  controls.addEventListener('change', () => {
    if (syncing) return;
    syncing = true;
    for (const other of viewers) {
      if (other === viewer) continue;
      other.camera.position.copy(camera.position);
      other.camera.quaternion.copy(camera.quaternion);
      other.controls.target.copy(controls.target);
      other.controls.update();
    }
    syncing = false;
    renderAll();
  });
  viewers.push(viewer);
  return viewer;
}

const toggle = document.getElementById('wireframe');
function applyWireframe() {
  const on = !toggle || toggle.checked;
  for (const v of viewers) v.wire.visible = on;
  renderAll();
}
if (toggle) toggle.addEventListener('change', applyWireframe);

const elements = Array.from(document.querySelectorAll('.viewer[data-mesh]'));
Promise.allSettled(elements.map(setUp)).then((results) => {
  const failed = results.filter((r) => r.status === 'rejected');
  for (const f of failed) console.error('viewer failed:', f.reason);
  applyWireframe();
  document.body.dataset.viewersReady = String(viewers.length);
  document.body.dataset.viewersFailed = String(failed.length);
});
