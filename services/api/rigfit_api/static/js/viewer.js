// The 3D view: a job's GLB export (armature, skinned meshes, the fitted animation) in three.js, played on a
// loop by an AnimationMixer, orbit controls, framed on the head bone when the export names it (else on the
// whole model). The container's data-* attributes report the state (clips, duration, time, playing).
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

export class Viewer {
  constructor(container) {
    this.container = container;
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    this.renderer.setSize(container.clientWidth, container.clientHeight);
    container.appendChild(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x37474f);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.0));
    const sun = new THREE.DirectionalLight(0xffffff, 1.5);
    sun.position.set(1, 2, 3);
    this.scene.add(sun);
    this.camera = new THREE.PerspectiveCamera(35, container.clientWidth / container.clientHeight, 0.001, 1000);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.clock = new THREE.Clock();
    this.mixer = null;
    this.model = null;
    this.playing = false;
    this.renderer.setAnimationLoop(() => this.tick());
  }

  // Shows the GLB in `buffer` (ArrayBuffer); resolves with the number of animation clips.
  // `forward`: the registration's forward_axis (Blender world axes), so the camera looks at the face.
  async load(buffer, headBone, forward) {
    const gltf = await new GLTFLoader().parseAsync(buffer, "");
    this.release();
    this.model = gltf.scene;
    this.scene.add(this.model);
    this.model.updateMatrixWorld(true);
    this.frame(headBone, forward);
    this.mixer = new THREE.AnimationMixer(this.model);
    const clip = gltf.animations[0];
    this.duration = clip ? clip.duration : 0;
    this.startTime = clip && clip.tracks.length ? Math.min(...clip.tracks.map((t) => t.times[0])) : 0;
    if (clip) this.mixer.clipAction(clip).setLoop(THREE.LoopRepeat).play();
    this.playing = Boolean(clip);
    this.container.dataset.clips = String(gltf.animations.length);
    this.container.dataset.duration = String(this.duration);
    return gltf.animations.length;
  }

  frame(headBone, forward) {
    const box = new THREE.Box3().setFromObject(this.model);
    const size = box.getSize(new THREE.Vector3()).length() || 1;
    let target = box.getCenter(new THREE.Vector3()), distance = size * 1.2;
    const head = headBone ? this.model.getObjectByName(THREE.PropertyBinding.sanitizeNodeName(headBone)) : null;
    if (head) {
      // the face: the box of the head joint and every joint below it, seen from a few times its size
      const joints = new THREE.Box3();
      head.traverse((o) => joints.expandByPoint(o.getWorldPosition(new THREE.Vector3())));
      target = joints.getCenter(new THREE.Vector3());
      distance = Math.max(joints.getSize(new THREE.Vector3()).length() * 3, size * 0.1);
      this.container.dataset.framed = "head";
    } else {
      this.container.dataset.framed = "model";
    }
    // Blender (Z up) to glTF (Y up): x -> x, y -> -z, z -> y
    const dir = { "+X": [1, 0, 0], "-X": [-1, 0, 0], "+Y": [0, 0, -1], "-Y": [0, 0, 1] }[forward] || [0, 0, 1];
    this.camera.position.copy(target).add(new THREE.Vector3(...dir).multiplyScalar(distance));
    this.camera.near = distance / 100; this.camera.far = distance * 100;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(target);
    this.controls.update();
  }

  // Takes the model out of the scene and frees its GPU buffers (geometries, materials, textures).
  release() {
    if (!this.model) return;
    this.scene.remove(this.model);
    this.model.traverse((o) => {
      o.geometry?.dispose();
      for (const m of [o.material].flat().filter(Boolean)) {
        for (const v of Object.values(m)) if (v?.isTexture) v.dispose();
        m.dispose();
      }
    });
  }

  // Removes the model (another job is shown).
  clear() {
    this.release();
    this.model = null; this.mixer = null; this.playing = false;
    for (const k of ["clips", "duration", "time", "playing", "framed"]) delete this.container.dataset[k];
  }

  toggle() { this.playing = !this.playing; return this.playing; }

  // Pauses and shows the animation `t` seconds after its first key.
  seek(t) {
    if (!this.mixer) return;
    this.playing = false;
    this.mixer.setTime(this.startTime + t);
  }

  tick() {
    const dt = this.clock.getDelta();
    if (this.mixer && this.playing) this.mixer.update(dt);
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
    if (this.mixer) {
      this.container.dataset.time = this.mixer.time.toFixed(3);
      this.container.dataset.playing = String(this.playing);
    }
  }
}
