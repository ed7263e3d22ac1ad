"""Crossing guard: stage 2's displacement is removed only where it makes new self-intersections."""
import numpy as np

from animamimic_addon.physics import guard as G
from animamimic_addon.physics import metrics as PM


def _sheets(n=12):
    """Two n x n grid sheets, z = 0 and z = 0.1, as one mesh (vertices (2 n^2, 3), faces)."""
    u = np.linspace(-1, 1, n)
    x, y = np.meshgrid(u, u, indexing="ij")
    grid = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    top = grid + [0.05, 0.03, 0.1]  # offset: generic position against the bottom grid
    return np.concatenate([grid, top]), np.concatenate([f, f + n * n])


def _push(v, T=9, dip_frame=4, depth=0.3):
    """(T, V, 3): every vertex drifts +0.01 x per frame; at ``dip_frame`` the top sheet's centre dips through the
    bottom."""
    traj = np.repeat(v[None], T, 0).astype(np.float64)
    traj[..., 0] += 0.01 * np.arange(T)[:, None]
    top = v[:, 2] > 0.05
    bump = np.exp(-((v[:, 0] ** 2 + v[:, 1] ** 2) / 0.1)) * top
    traj[dip_frame, :, 2] -= depth * bump
    return traj


def test_new_crossings_are_removed_and_the_rest_of_the_displacement_kept():
    v, f = _sheets()
    ref = np.repeat(v[None], 9, 0)
    traj = _push(v)
    assert PM.self_intersections(traj[4], f) > 0 and all(PM.self_intersections(r, f) == 0 for r in ref)
    out, info = G.without_new_crossings(traj, ref, v, f)
    assert all(PM.self_intersections(x, f) == 0 for x in out)
    assert info["new_crossings_found"] > 0 and info["frames_reverted"] == 0
    # untouched where nothing crosses: frames far from the dip, and the sheets' corners at the dip
    for t in (0, 1, 7, 8):
        assert np.allclose(out[t], traj[t])
    corners = np.abs(v[:, :2]).min(1) > 0.8
    assert np.allclose(out[4][corners], traj[4][corners])
    # faded in time: the frames next to the dip keep part of their drift near the centre, not all of it
    centre = (np.abs(v[:, :2]).max(1) < 0.1) & (v[:, 2] > 0.05)
    kept = (out[:, centre, 0] - ref[:, centre, 0]) / np.maximum(traj[:, centre, 0] - ref[:, centre, 0], 1e-12)
    assert kept[4].max() < 0.5 and np.all(kept[3] > kept[4]) and np.all(kept[5] > kept[4]) and kept[[3, 5]].max() < 1.0


def test_crossings_skinning_already_has_are_left_alone():
    v, f = _sheets()
    ref = _push(v)  # the reference itself crosses at frame 4
    traj = ref + np.array([0.0, 0.02, 0.0])  # the displacement adds no crossing of its own
    out, info = G.without_new_crossings(traj, ref, v, f)
    assert np.allclose(out, traj) and info["new_crossings_found"] == 0 and info["displacement_kept"] == 1.0


def test_split_vertices_move_together():
    v, f = _sheets()
    # split the top sheet's centre vertex: a second copy at the same position used by half its faces
    c = int(np.argmin(np.linalg.norm(v - [0.05, 0.03, 0.1], axis=1)))
    v2 = np.concatenate([v, v[c:c + 1]])
    f2 = f.copy()
    uses = np.nonzero((f2 == c).any(1))[0][::2]
    f2[uses] = np.where(f2[uses] == c, len(v), f2[uses])
    out, _ = G.without_new_crossings(_push(v2), np.repeat(v2[None], 9, 0), v2, f2)
    assert np.allclose(out[:, c], out[:, -1])  # the seam does not open
    assert all(PM.self_intersections(x, f2) == 0 for x in out)


def test_a_frame_still_crossing_after_the_last_round_falls_back_to_skinning_with_a_fade():
    v, f = _sheets()
    ref = np.repeat(v[None], 9, 0)
    traj = _push(v)
    out, info = G.without_new_crossings(traj, ref, v, f, rings=0, frames=2, rounds=1)  # one round is not enough here
    assert info["frames_reverted"] == 1
    assert np.allclose(out[4], ref[4]) and all(PM.self_intersections(x, f) == 0 for x in out)
    drift = (out[:, :, 0] - ref[:, :, 0]) / (traj[:, :, 0] - ref[:, :, 0] + 1e-30)  # share of the drift kept
    assert np.allclose(drift[[3, 5]], 1 / 3) and np.allclose(drift[[2, 6]], 2 / 3)  # no pop at frame 4
    assert np.allclose(out[[0, 1, 7, 8]], traj[[0, 1, 7, 8]])


def test_silhouette_hold_stops_vertices_short_of_the_contour_and_fades():
    v, f = _sheets(16)
    T = 7
    ref = np.repeat(v[None], T, 0)
    traj = ref + np.array([0.0, 0.0, 0.02])  # a small displacement everywhere
    move = np.full((T, len(v)), 2.0)  # that moves each vertex 2 px in the image
    contour = np.full((T, len(v)), 20.0)  # far from the contour ...
    edge = np.abs(v[:, 0]) > 0.99  # ... but the sheets' x-edges, in frame 3, lie on it
    contour[3, edge] = 0.5
    near = (np.abs(v[:, 0]) > 0.8) & ~edge  # 2 px inside it: they may move half a px (1 px margin)
    contour[3, near] = 2.0
    out, info = G.silhouette_hold(traj, ref, move, contour, v, f, margin=1.0)
    kept = (out - ref)[..., 2] / 0.02
    assert np.allclose(kept[3, edge], 0.0)  # nothing crosses the contour
    assert np.all(kept[3, near] <= 0.5 + 1e-9)  # at most the share that stays 1 px short of it
    assert np.allclose(kept[0], 1.0) and np.allclose(kept[6], 1.0)  # other frames: untouched beyond the fade
    assert 0.0 < kept[2, edge].min() < 1.0  # the frame next to it: faded, not switched
    centre = np.abs(v[:, 0]) < 0.3
    assert np.allclose(kept[3, centre], 1.0)  # far from the contour: all of it
    assert 0.0 < info["displacement_kept"] < 1.0 and 0.0 < info["vertices_held"] < 1.0
    # split copies of a vertex move together (welded by rest position)
    vs, fs = np.concatenate([v, v[:1]]), np.concatenate([f, [[len(v), 1, 2]]])
    out2, _ = G.silhouette_hold(np.concatenate([traj, traj[:, :1]], 1), np.concatenate([ref, ref[:, :1]], 1),
                                np.concatenate([move, move[:, :1]], 1),
                                np.concatenate([contour, np.full((T, 1), 0.5)], 1), vs, fs)
    assert np.allclose(out2[:, 0], out2[:, -1]) and np.allclose(out2[:, 0], ref[:, 0])



def test_silhouette_hold_keeps_the_displacement_along_the_camera_rays():
    v, f = _sheets(8)
    T, eye = 3, np.array([0.0, 0.0, 5.0])
    ref = np.repeat(v[None], T, 0)
    ray = (v - eye) / np.linalg.norm(v - eye, axis=1, keepdims=True)
    side = np.cross(ray, [0.0, 1.0, 0.0])
    traj = ref + 0.03 * ray + 0.02 * side  # a part along each vertex's ray, a part across it
    move, contour = np.full((T, len(v)), 2.0), np.full((T, len(v)), 0.5)  # everything on the contour
    out, info = G.silhouette_hold(traj, ref, move, contour, v, f, eye=eye)
    assert np.allclose(out - ref, 0.03 * ray)  # along the ray it stays: it does not move in the image
    assert np.allclose(G.silhouette_hold(traj, ref, move, contour, v, f)[0], ref)  # without the eye: all held

def test_changed_silhouette_pixels_are_reverted_until_the_outline_is_skinnings():
    import torch

    from animamimic_addon.camera import Camera, intrinsics, look_at
    from animamimic_addon.render import render

    v, f = _sheets()
    v, f = v[: len(v) // 2], f[: len(f) // 2]  # one sheet, z = 0, seen from above
    cam = Camera(intrinsics(64, 64, 40), look_at((0, 0, 4), (0, 0, 0), up=(0, 1, 0)), 64, 64)

    def coverage(ts, poses):  # the frames of a batch rendered together
        out = render(torch.as_tensor(poses), torch.as_tensor(f), cam, outputs=("alpha", "face_id"))
        return (out["alpha"] > 0.5).numpy(), out["face_id"].numpy()

    T = 5
    ref = np.repeat(v[None], T, 0)
    traj = ref.copy()
    inner = np.abs(v[:, :2]).max(1) < 0.5
    traj[:, inner, 2] += 0.02 * np.arange(1, T + 1)[:, None]  # the middle bulges towards the camera
    edge = v[:, 0] > 0.95
    traj[2:4, edge, 0] += 0.15  # and the right edge pushes out of the outline in frames 2-3
    check = G.changed_silhouette(coverage, ref)
    first = check(np.arange(T), traj)
    assert len(first[2]) > 0 and len(first[0]) == 0  # the bulge alone leaves the outline be
    assert [len(x) for x in check(np.array([2, 0]), traj[[2, 0]])] == [len(first[2]), 0]  # any frames, any order
    out, info = G.revert_where(traj, ref, v, f, {"silhouette": check}, batch=2)
    assert info["found"]["silhouette"] > 0 and info["frames_reverted"] == 0
    assert all(len(x) == 0 for x in check(np.arange(T), out))  # every outline is skinning's again
    middle = np.abs(v[:, :2]).max(1) < 0.3  # beyond the fade's two rings from the blamed faces
    assert np.allclose(out[:, middle], traj[:, middle])  # the bulge there is all kept
    assert np.allclose(out[[0, 1, 4]][:, edge], ref[[0, 1, 4]][:, edge])
    assert np.abs(out[2:4, edge, 0] - ref[2:4, edge, 0]).max() < 0.15


def test_a_frame_whose_blamed_faces_are_already_skinnings_is_reverted_not_forgotten():
    v, f = _sheets()
    ref = np.repeat(v[None], 8, 0)
    traj = ref + np.array([0.01, 0.0, 0.0])

    def faults(ts, poses):  # frame 2 stays at fault while anything in it moved, but only ever blames face 0
        return [np.array([0]) if t == 2 and np.abs(p - ref[t]).max() > 0 else np.zeros(0, np.int64)
                for t, p in zip(ts, poses)]

    out, info = G.revert_where(traj, ref, v, f, {"stuck": faults})
    assert info["frames_reverted"] == 1 and np.allclose(out[2], ref[2])
    assert all(len(x) == 0 for x in faults(np.arange(8), out))
    assert np.allclose(out[5:], traj[5:]) and not np.allclose(out[3], ref[3])  # faded over 2 frames, not popped


def test_shading_check_blames_only_enough_of_the_worst_pixels_to_cover_the_frames_excess():
    ref = np.zeros((1, 3, 3))
    fid = np.arange(16).reshape(4, 4)
    grown = np.zeros((4, 4))
    grown[0, 0], grown[1, 1], grown[2, 2], grown[3, 3] = 0.5, 0.3, -0.6, 0.2  # net +0.4 over the frame

    def shading(ts, poses):
        return np.stack([grown if np.abs(p).max() > 0 else np.zeros((4, 4)) for p in poses]), np.stack([fid] * len(ts))

    check = G.worse_shading(shading, ref)
    moved = np.ones((1, 3, 3))
    assert check([0], moved)[0].tolist() == [0]  # the worst pixel covers the excess alone
    grown[2, 2] = -0.1  # net +0.9: the two worst, then the third, are needed
    assert check([0], moved)[0].tolist() == [0, 5, 15]
    grown[2, 2] = -1.5  # net gain: no fault, though pixels grew
    assert len(check([0], moved)[0]) == 0 and len(check([0], ref)[0]) == 0


def test_new_crossings_with_one_broad_phase_a_frame_equal_the_plain_check_as_the_pose_shrinks_and_grows():
    """The check's broad phase (skinning's spheres grown by the first pose's displacement) serves later poses of the
    frame exactly: the faces it blames are those of the pairs a full check finds that skinning does not have."""
    v, f = _sheets()
    ref = np.repeat(v[None], 2, 0)
    traj = _push(v, T=2, dip_frame=1)
    rng = np.random.default_rng(3)
    check = G.new_crossings(ref, f)

    def plain(pose):
        skin = {tuple(p) for p in PM.crossing_pairs(ref[1], f)}
        return sorted(int(i) for p in PM.crossing_pairs(pose, f) if tuple(p) not in skin for i in p)

    disp = traj[1] - ref[1]
    for scale in (1.0, 0.6, 0.6 * rng.random((len(v), 1)), 1.5):  # the guard shrinks it; a larger one re-plans
        pose = ref[1] + scale * disp
        got = check(np.array([1]), pose[None])[0]
        assert sorted(got.tolist()) == plain(pose)
    assert len(plain(ref[1] + 1.5 * disp)) > 0
