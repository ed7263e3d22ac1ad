"""Regenerate the bundled demo: the CC0 Quaternius horse and reference frames from its walk clip.

    python demo/make_demo.py [--asset ../shared/assets/quaternius_Horse.glb]

Writes demo/horse.glb (the asset as published; batch.py --demo strips its rig, so the
pipeline sees a static mesh), demo/frames/frame_####.png (the clip eased in from the rest
pose, as an image-to-video model starts from the canonical image) and demo/camera.json.
"""
import argparse
import json
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def main():
    from animamimic_addon import camera as C
    from animamimic_addon import kinematics
    from animamimic_addon.io import frames as frames_io
    from animamimic_addon.io import gltf
    from animamimic_addon.render.clips import ease_in_from_rest, pick_clip, render_frames

    p = argparse.ArgumentParser()
    p.add_argument("--asset", default=str(HERE.parent.parent / "shared" / "assets" / "quaternius_Horse.glb"))
    p.add_argument("--clip", default="AnimalArmature|Walk")
    p.add_argument("--azimuth", type=float, default=60.0, help="camera azimuth about +Z (0 = front)")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--fps", type=float, default=24.0)
    p.add_argument("--res", type=int, default=256)
    a = p.parse_args()
    asset = gltf.load_asset(a.asset)
    clip = pick_clip(asset, a.fps, a.clip)
    motion = ease_in_from_rest(gltf.sample_clip(asset, clip, a.fps, a.frames), 6)
    verts = kinematics.motion_vertices(asset.rig, motion, asset.mesh.vertices)
    cam = C.frame_object(verts.reshape(-1, 3), a.res, a.res, azimuth_deg=a.azimuth)
    rgb, _ = render_frames(verts, asset.mesh, cam)
    out = HERE / "frames"
    if out.exists():
        shutil.rmtree(out)
    frames_io.save_frames(rgb, str(out))
    (HERE / "camera.json").write_text(json.dumps(cam.to_dict(), indent=1))
    if Path(a.asset).resolve() != (HERE / "horse.glb").resolve():
        shutil.copyfile(a.asset, HERE / "horse.glb")
    print(f"demo: clip {clip!r}, {len(rgb)} frames at {a.res} px -> {out}")


if __name__ == "__main__":
    main()
