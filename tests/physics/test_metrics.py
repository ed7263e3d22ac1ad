import numpy as np
import torch
import trimesh

from animamimic_addon import kinematics as kin
from animamimic_addon.physics import metrics


def test_area_distortion_zero_for_rigid_motion_positive_for_scaling():
    s = trimesh.creation.icosphere(2)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    a = 0.5
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    assert metrics.area_distortion((v @ R.T + 1)[None], v, f) < 1e-12
    d = metrics.area_distortion((v * np.array([1, 1, 2.0]))[None], v, f)
    assert 0.1 < d < np.log(2) + 1e-9


def test_lbs_twist_distorts_blend_region():
    from animamimic_addon.fit.synthetic import chain_rig, cylinder_mesh

    mesh = cylinder_mesh()
    rig = chain_rig(mesh, 2)
    R = np.tile(np.eye(3, dtype=np.float32), (1, 2, 1, 1))
    R[0, 1] = kin.axis_angle_to_matrix(torch.tensor([0.0, 0.0, 2.5])).numpy()  # candy-wrapper twist
    from animamimic_addon.records import Motion

    y = kin.motion_vertices(rig, Motion(24.0, R, np.zeros((1, 2, 3), np.float32)), mesh.vertices)
    mask = metrics.blend_faces(rig, mesh.faces)
    assert 0 < mask.sum() < len(mask)
    d_blend = metrics.area_distortion(y, mesh.vertices, mesh.faces, mask)
    d_all = metrics.area_distortion(y, mesh.vertices, mesh.faces)
    assert d_blend > 0.1 and d_blend > d_all


def test_self_intersections_zero_on_sphere_positive_on_overlap():
    s = trimesh.creation.icosphere(2)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    assert metrics.self_intersections(v, f) == 0
    v2 = np.concatenate([v, v + np.array([0.93, 0.11, 0.07])])
    f2 = np.concatenate([f, f + len(v)])
    n = metrics.self_intersections(v2, f2)
    assert n > 20
    assert metrics.self_intersections_per_frame(
        np.stack([v2, v2 @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]).T + 3]), f2) == [n, n]


def test_candidate_pairs_equal_brute_force_with_a_few_huge_faces():
    rng = np.random.default_rng(3)
    small = rng.uniform(-1, 1, (300, 1, 3)) + 0.05 * rng.standard_normal((300, 3, 3))  # 300 little triangles
    huge = rng.uniform(-1, 1, (3, 3, 3)) * 2.0  # and 3 big ones spanning the cloud
    tris = np.concatenate([small, huge]).reshape(-1, 3)
    faces = np.arange(len(tris)).reshape(-1, 3)
    faces[5] = faces[4]  # two faces sharing vertices are never candidates
    got = {tuple(p) for p in metrics.candidate_pairs(tris, faces)}
    t = tris[faces]
    c = t.mean(1)
    r = np.linalg.norm(t - c[:, None], axis=-1).max(1)
    want = {(i, j) for i in range(len(faces)) for j in range(i + 1, len(faces))
            if np.linalg.norm(c[i] - c[j]) <= r[i] + r[j] and not set(faces[i]) & set(faces[j])}
    assert got == want and any(i >= 300 or j >= 300 for i, j in want)


def test_one_side_rejects_only_triangles_that_cannot_cross():
    P = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]] * 3)  # the z = 0 plane
    Q = np.array([[[0.2, 0.2, 0.1], [0.5, 0.2, 0.3], [0.2, 0.5, 0.2]],  # above: cannot cross
                  [[0.2, 0.2, -0.1], [0.5, 0.2, 0.3], [0.2, 0.5, 0.2]],  # straddles
                  [[0.2, 0.2, 0.0], [0.5, 0.2, 0.3], [0.2, 0.5, 0.2]]])  # touches: left to the exact test
    assert metrics.one_side(P, Q).tolist() == [True, False, False]
    # crossing_pairs with the rejection equals the plain edge test on a self-crossing mesh
    a = trimesh.creation.icosphere(2)
    b = a.copy()
    b.apply_translation([0.9, 0.1, 0.05])
    m = trimesh.util.concatenate([a, b])
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    pairs = metrics.candidate_pairs(v, f)
    A, B = v[f[pairs[:, 0]]], v[f[pairs[:, 1]]]
    hit = np.zeros(len(pairs), bool)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        hit |= metrics._segment_hits(A[:, i], A[:, j], B) | metrics._segment_hits(B[:, i], B[:, j], A)
    got = metrics.crossing_pairs(v, f)
    assert hit.sum() > 0 and np.array_equal(got, pairs[hit])



def test_crossings_ignore_rounding_of_seams_and_coplanar_overlaps():
    """Split seams and coplanar overlapping pieces stay uncrossed under 1e-7 relative noise; real crossings count."""
    g = np.linspace(0.0, 1.0, 7)
    X, Y = np.meshgrid(g, g, indexing="ij")
    grid = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1) + np.array([3.0, 2.0, 1.0])
    idx = np.arange(X.size).reshape(7, 7)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], 0)
    sheet, fs = grid[tri].reshape(-1, 3), np.arange(3 * len(tri)).reshape(-1, 3)  # every face's corners split
    patch = fs[np.abs(grid[tri].mean(1)[:, :2] - [3.5, 2.5]).max(1) < 0.25]
    copy = sheet[patch.reshape(-1)] + [0.013, 0.007, 0.0]  # coplanar, overlapping
    faces = np.concatenate([fs, len(sheet) + np.arange(patch.size).reshape(-1, 3)], 0)
    flat = np.concatenate([sheet, copy], 0)
    noisy = flat * (1 + 1e-7 * np.random.default_rng(0).standard_normal(flat.shape))
    assert metrics.self_intersections(flat, faces) == metrics.self_intersections(noisy, faces) == 0
    assert len(metrics.crossing_pairs(noisy, faces, contact=0.0)) > 0  # the plain edge test is fooled by the noise
    # the copy tilted through the sheet: by 0.1 rad it crosses, by 1e-7 rad it only touches
    c = copy.mean(0) + [0.0, 0.05, 0.0]  # an axis through no vertex row
    for angle, crosses in ((0.1, True), (1e-7, False)):
        R = np.array([[1.0, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
        tilted = np.concatenate([sheet, (copy - c) @ R.T + c], 0)
        assert (metrics.self_intersections(tilted, faces) > 0) == crosses


def test_crossings_of_chosen_faces_and_since_an_earlier_pose_equal_the_full_check():
    """``only`` keeps exactly the full check's pairs with a chosen face; a re-check after some faces moved (the crossing
    guard's later rounds) equals a full check of the new pose."""
    from animamimic_addon.physics.guard import crossing_pairs_since

    a = trimesh.creation.icosphere(3)
    b = a.copy()
    b.apply_translation([0.9, 0.1, 0.05])
    m = trimesh.util.concatenate([a, b])
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    rng = np.random.default_rng(1)
    full = {tuple(p) for p in metrics.crossing_pairs(v, f)}
    only = rng.random(len(f)) < 0.1
    got = {tuple(p) for p in metrics.crossing_pairs(v, f, only=only)}
    assert got == {p for p in full if only[p[0]] or only[p[1]]} and 0 < len(got) < len(full)
    before = (v, metrics.crossing_pairs(v, f))
    inner = np.nonzero(np.abs(v[:, 0] - 0.45) < 0.3)[0]  # move the crossing zone (not the bounding box)
    w = v.copy()
    w[inner] += 0.03 * rng.standard_normal((len(inner), 3))
    assert np.array_equal(w.max(0), v.max(0)) and np.array_equal(w.min(0), v.min(0))
    again = {tuple(p) for p in crossing_pairs_since(w, f, before)}
    assert again == {tuple(p) for p in metrics.crossing_pairs(w, f)} and again != full
    assert crossing_pairs_since(v, f, before) is before[1]  # nothing moved: the earlier verdict
