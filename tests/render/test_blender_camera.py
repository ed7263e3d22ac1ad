"""Engine camera vs a real Blender camera (bpy): projection to 0.01 px and a Cycles silhouette."""
import math
import os
import tempfile

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
import torch  # noqa: E402
import trimesh  # noqa: E402
from bpy_extras.object_utils import world_to_camera_view  # noqa: E402
from mathutils import Euler, Matrix, Vector  # noqa: E402

from animamimic_addon.camera import Camera, frame_object  # noqa: E402
from animamimic_addon.render import project, rasterize  # noqa: E402

VARIANTS = [
    # lens, sensor_w, sensor_h, fit, shift_x, shift_y, res_x, res_y, pixel_aspect_x, pixel_aspect_y
    (50.0, 36.0, 24.0, "AUTO", 0.0, 0.0, 64, 48, 1.0, 1.0),
    (35.0, 36.0, 24.0, "AUTO", 0.1, -0.05, 48, 64, 1.0, 1.0),
    (24.0, 32.0, 18.0, "HORIZONTAL", -0.2, 0.15, 120, 40, 1.0, 1.0),
    (85.0, 36.0, 24.0, "VERTICAL", 0.05, 0.3, 50, 70, 1.0, 1.0),
    (40.0, 30.0, 30.0, "VERTICAL", 0.0, 0.1, 90, 60, 2.0, 1.0),
    (28.0, 36.0, 20.0, "AUTO", -0.1, 0.0, 64, 60, 1.0, 1.5),
]


def _new_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


def _make_camera(scene, lens, sw, sh, fit, sx, sy, W, H, pax, pay, loc=(0.4, -6.0, 1.3), rot=(80.0, 3.0, 8.0)):
    data = bpy.data.cameras.new("cam")
    data.lens, data.sensor_width, data.sensor_height, data.sensor_fit = lens, sw, sh, fit
    data.shift_x, data.shift_y = sx, sy
    data.clip_start, data.clip_end = 0.05, 100.0
    obj = bpy.data.objects.new("cam", data)
    scene.collection.objects.link(obj)
    obj.location = loc
    obj.rotation_euler = Euler([math.radians(a) for a in rot], "XYZ")
    scene.camera = obj
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = W, H, 100
    r.pixel_aspect_x, r.pixel_aspect_y = pax, pay
    bpy.context.view_layer.update()
    return obj


def _engine_camera(scene, obj):
    d, r = obj.data, scene.render
    return Camera.from_blender(np.array(obj.matrix_world), d.lens, d.sensor_width, d.sensor_height, d.sensor_fit,
                               d.shift_x, d.shift_y, d.clip_start, d.clip_end, r.resolution_x, r.resolution_y,
                               r.pixel_aspect_x / r.pixel_aspect_y)


def _blender_pixels(scene, obj, pts):
    W, H = scene.render.resolution_x, scene.render.resolution_y
    out = []
    for p in pts:
        c = world_to_camera_view(scene, obj, Vector(p))
        out.append((c.x * W, (1.0 - c.y) * H, c.z))
    return np.array(out)


@pytest.mark.parametrize("variant", VARIANTS)
def test_projection_matches_blender(variant):
    scene = _new_scene()
    obj = _make_camera(scene, *variant)
    cam = _engine_camera(scene, obj)
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1.5, 1.5, size=(200, 3))
    ref = _blender_pixels(scene, obj, pts)
    xy, z = project(torch.tensor(pts), cam)
    assert np.abs(xy.numpy() - ref[:, :2]).max() < 0.01
    assert np.abs(z.numpy() - ref[:, 2]).max() < 1e-6


def test_scaled_camera_object_and_round_trip():
    scene = _new_scene()
    obj = _make_camera(scene, 50.0, 36.0, 24.0, "AUTO", 0.1, 0.05, 80, 60, 1.0, 1.0)
    obj.scale = (2.0, 2.0, 2.0)  # Blender ignores camera object scale for projection
    bpy.context.view_layer.update()
    pts = np.random.default_rng(2).uniform(-1, 1, size=(50, 3))
    cam = _engine_camera(scene, obj)
    assert np.abs(project(torch.tensor(pts), cam)[0].numpy() - _blender_pixels(scene, obj, pts)[:, :2]).max() < 0.01
    # engine camera -> Blender camera -> same pixels
    m = trimesh.creation.icosphere(2)
    ecam = frame_object(m.vertices, 72, 40, azimuth_deg=35, elevation_deg=20)
    ecam.K[0, 2] += 3.0  # off-centre principal point -> shift
    ecam.K[1, 2] -= 2.0
    ecam.K[1, 1] *= 1.25  # non-square pixels
    p = ecam.to_blender()
    scene = _new_scene()
    data = bpy.data.cameras.new("cam2")
    data.lens, data.sensor_width, data.sensor_height, data.sensor_fit = (p["lens_mm"], p["sensor_width"],
                                                                         p["sensor_height"], p["sensor_fit"])
    data.shift_x, data.shift_y, data.clip_start, data.clip_end = p["shift_x"], p["shift_y"], p["clip_start"], p[
        "clip_end"]
    obj2 = bpy.data.objects.new("cam2", data)
    scene.collection.objects.link(obj2)
    obj2.matrix_world = Matrix(p["matrix_world"])
    scene.camera = obj2
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = p["res_x"], p["res_y"], 100
    if p["pixel_aspect"] >= 1:
        r.pixel_aspect_x, r.pixel_aspect_y = p["pixel_aspect"], 1.0
    else:
        r.pixel_aspect_x, r.pixel_aspect_y = 1.0, 1.0 / p["pixel_aspect"]
    bpy.context.view_layer.update()
    ref = _blender_pixels(scene, obj2, m.vertices)
    xy, _ = project(torch.tensor(m.vertices), ecam)
    assert np.abs(xy.numpy() - ref[:, :2]).max() < 0.01


def test_cycles_silhouette_matches_hard_raster():
    """Cycles render (film transparent: alpha = pixel coverage) of a mesh vs the engine's hard silhouette."""
    scene = _new_scene()
    m = trimesh.creation.icosphere(3)
    v = m.vertices * np.array([1.0, 0.7, 1.3])
    v = v * (1 + 0.2 * np.sin(3 * v[:, :1]))
    mesh = bpy.data.meshes.new("blob")
    mesh.from_pydata(v.tolist(), [], m.faces.tolist())
    mesh.update()
    ob = bpy.data.objects.new("blob", mesh)
    scene.collection.objects.link(ob)
    W, H = 64, 48
    obj = _make_camera(scene, 50.0, 36.0, 24.0, "AUTO", 0.03, -0.02, W, H, 1.0, 1.0, loc=(0.8, -7.5, 1.2),
                       rot=(82.0, 0.0, 6.0))
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 64
    scene.cycles.use_denoising = False
    scene.cycles.max_bounces = 0
    scene.render.film_transparent = True
    scene.render.filter_size = 0.01  # box-like pixel filter: alpha = exact coverage of the pixel square
    scene.world = bpy.data.worlds.new("black")
    out = os.path.join(tempfile.mkdtemp(prefix="am-render-"), "sil.png")
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    scene.render.filepath = out
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(out)
    px = np.array(img.pixels[:], dtype=np.float32).reshape(H, W, 4)[::-1]  # Blender rows start at the bottom
    alpha = px[..., 3]
    cam = _engine_camera(scene, obj)
    fr = rasterize(torch.tensor(v, dtype=torch.float64)[None], torch.tensor(m.faces), cam)
    mask = fr.mask[0].numpy()
    ref = alpha > 0.5
    iou = (ref & mask).sum() / (ref | mask).sum()
    assert mask.sum() > 300
    print("cycles IoU", iou, "mismatched", int((ref != mask).sum()), "of", int(mask.sum()))
    assert iou > 0.98, iou
    # disagreements are only boundary pixels with partial coverage
    diff = ref != mask
    assert (np.abs(alpha[diff] - 0.5) < 0.45).all()
