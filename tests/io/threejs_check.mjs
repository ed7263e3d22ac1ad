// Load a .glb with three.js's GLTFLoader (as a web game would), play one clip with an
// AnimationMixer and print, at given frames, every bone's skinning matrix
// (bone.matrixWorld * boneInverse: rest world point -> posed world point, glTF Y-up) and every
// morph target's weight, as JSON on stdout.
//
//   node tests/io/threejs_check.mjs RESULT.glb FPS FRAMES [CLIP]
//
// FRAMES: comma-separated Blender frames (1,3,6), sampled at time frame / FPS (Blender's exporter
// writes key times that way); CLIP: the clip's name (default: the first clip).
// Node has no DOM: images are not decoded (textures load as null).
import { readFileSync } from "node:fs";

globalThis.self = globalThis;
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";

const [path, fpsArg, framesArg, clipName] = process.argv.slice(2);
if (!path || !fpsArg || !framesArg) {
  console.error("usage: node threejs_check.mjs RESULT.glb FPS FRAMES [CLIP]");
  process.exit(2);
}
const fps = Number(fpsArg);
const frames = framesArg.split(",").map(Number);
const warnings = [];
const origWarn = console.warn;
console.warn = (...a) => warnings.push(a.join(" "));
console.error = (...a) => warnings.push(a.join(" "));

const buf = readFileSync(path);
const data = buf.buffer.slice(buf.byteOffset, buf.byteOffset + buf.byteLength);
const loader = new GLTFLoader();
loader.parse(data, "", (gltf) => {
  const clips = gltf.animations.map((c) => ({
    name: c.name,
    duration: c.duration,
    tracks: c.tracks.length,
    morph_tracks: c.tracks.filter((t) => t.name.endsWith(".morphTargetInfluences")).length,
  }));
  const clip = clipName ? gltf.animations.find((c) => c.name === clipName) : gltf.animations[0];
  const out = { clips, warnings, samples: [] };
  if (!clip) {
    out.error = `no clip ${clipName}`;
    process.stdout.write(JSON.stringify(out));
    return;
  }
  const root = gltf.scene;
  const mixer = new THREE.AnimationMixer(root);
  const action = mixer.clipAction(clip);
  action.setLoop(THREE.LoopOnce, 1);
  action.clampWhenFinished = true;
  action.play();
  let t0 = Infinity;
  for (const tr of clip.tracks) t0 = Math.min(t0, tr.times[0]);
  out.t0 = t0;
  const skinned = [];
  const morphed = [];
  root.traverse((o) => {
    if (o.isSkinnedMesh) skinned.push(o);
    if (o.isMesh && o.morphTargetInfluences) morphed.push(o);
  });
  for (const f of frames) {
    const t = f / fps;
    action.time = t;  // scrub: the action's own clock, then one zero-length mixer step applies it
    mixer.update(0);
    root.updateMatrixWorld(true);
    const skin = {};
    for (const m of skinned) {
      const sk = m.skeleton;
      sk.bones.forEach((b, i) => {
        const s = new THREE.Matrix4().multiplyMatrices(b.matrixWorld, sk.boneInverses[i]);
        // bind matrix: the mesh's world matrix when bound (three applies bindMatrixInverse after)
        s.multiply(m.bindMatrix).premultiply(m.matrixWorld.clone().multiply(m.bindMatrixInverse));
        s.multiply(new THREE.Matrix4().copy(m.matrixWorld).invert());
        skin[b.name] = s.toArray();
      });
    }
    const morph = {};
    for (const m of morphed) {
      const names = Object.entries(m.morphTargetDictionary || {});
      const w = {};
      for (const [n, i] of names) w[n] = m.morphTargetInfluences[i];
      morph[m.name] = Object.assign(morph[m.name] || {}, w);
    }
    out.samples.push({ frame: f, time: t, skin, morph });
  }
  console.warn = origWarn;
  process.stdout.write(JSON.stringify(out));
}, (err) => {
  process.stdout.write(JSON.stringify({ error: String(err && err.message || err), warnings }));
  process.exit(1);
});
