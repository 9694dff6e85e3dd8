import colorsys

import numpy as np
import pytest
import trimesh

from dwg.runtime.cameras import spherical_camera
from dwg.runtime.smplx_tables import OPENPOSE_BODY18_FACE_POINTS
from dwg.train.poses import a_pose
from dwg.train.occlusion import OcclusionCuller
from dwg.train.openpose import (OPENPOSE_COLORS, OPENPOSE_HAND_EDGES, OPENPOSE_LIMBS, SkeletonError, draw_openpose,
                                project_keypoints, skeleton_image)

NAN18 = np.full((18, 2), np.nan)
NAN21 = np.full((21, 2), np.nan)
NAN68 = np.full((68, 2), np.nan)
# ControlNet v1.1 openpose constants, written out independently of the module (from the annotator in
# lllyasviel/ControlNet-v1-1-nightly).
COLORS = [(255, 0, 0), (255, 85, 0), (255, 170, 0), (255, 255, 0), (170, 255, 0), (85, 255, 0), (0, 255, 0),
          (0, 255, 85), (0, 255, 170), (0, 255, 255), (0, 170, 255), (0, 85, 255), (0, 0, 255), (85, 0, 255),
          (170, 0, 255), (255, 0, 255), (255, 0, 170), (255, 0, 85)]
LIMBS_1BASED = [(2, 3), (2, 6), (3, 4), (4, 5), (6, 7), (7, 8), (2, 9), (9, 10), (10, 11), (2, 12), (12, 13),
                (13, 14), (2, 1), (1, 15), (15, 17), (1, 16), (16, 18)]


def limb_color(i):
    return np.floor(np.array(COLORS[i]) * 0.6)


def covered(column):
    rows = np.flatnonzero(column.any(axis=-1))
    return rows.min(), rows.max()


def test_tables_match_reference():
    np.testing.assert_array_equal(OPENPOSE_COLORS, COLORS)
    np.testing.assert_array_equal(OPENPOSE_LIMBS + 1, LIMBS_1BASED)
    assert len(OPENPOSE_HAND_EDGES) == 20


@pytest.mark.parametrize("size, half_width, radius", [(512, 4, 4), (1024, 8, 8), (256, 2, 2)])
def test_single_limb_colour_and_width(size, half_width, radius):
    body = NAN18.copy()
    body[1] = [50.5, 100.5]   # neck
    body[2] = [250.5, 100.5]  # right shoulder: limb 0 (neck - right shoulder)
    img = draw_openpose(body, None, None, None, size, size)
    assert img.shape == (size, size, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img[100, 150], limb_color(0))  # 0.6 of (255, 0, 0)
    assert covered(img[:, 150]) == (100 - half_width, 100 + half_width)
    # Points at full colour, filled circles.
    np.testing.assert_array_equal(img[100, 50], COLORS[1])
    np.testing.assert_array_equal(img[100, 250], COLORS[2])
    # The dots (radius r) stick out past the limb's ends by exactly r.
    np.testing.assert_array_equal(img[100, 50 - radius], COLORS[1])
    np.testing.assert_array_equal(img[100, 250 + radius], COLORS[2])
    assert not img[:, : 50 - radius].any() and not img[:, 250 + radius + 1:].any()
    # Nothing but red-ish channels: green and blue are zero along the limb.
    assert img[:, 60:240, 1:].max() == 0


def test_every_limb_colour_at_its_midpoint():
    for i, (a, b) in enumerate(np.array(LIMBS_1BASED) - 1):
        body = NAN18.copy()
        body[a] = [100.5, 300.5]
        body[b] = [400.5, 200.5]
        img = draw_openpose(body, None, None, None, 512, 512)
        np.testing.assert_array_equal(img[250, 250], limb_color(i), err_msg=f"limb {i}")
        np.testing.assert_array_equal(img[300, 100], COLORS[a])
        np.testing.assert_array_equal(img[200, 400], COLORS[b])


def test_limb_order_later_over_earlier():
    body = NAN18.copy()
    body[8], body[9] = [100.5, 256.5], [400.5, 256.5]    # limb 7 (R hip - R knee), horizontal
    body[11], body[12] = [256.5, 100.5], [256.5, 400.5]  # limb 10 (L hip - L knee), vertical
    img = draw_openpose(body, None, None, None, 512, 512)
    np.testing.assert_array_equal(img[256, 256], limb_color(10))
    np.testing.assert_array_equal(img[256, 200], limb_color(7))
    np.testing.assert_array_equal(img[200, 256], limb_color(10))
    # Points go over limbs: R knee's dot sits on limb 7's end.
    np.testing.assert_array_equal(img[256, 400], COLORS[9])


def test_hand_edge_colours_points_and_widths():
    for i, (a, b) in enumerate(OPENPOSE_HAND_EDGES):
        hand = NAN21.copy()
        hand[a], hand[b] = [20.5, 40.5], [60.5, 40.5]
        img = draw_openpose(None, hand, None, None, 128, 128)
        expected = np.array(colorsys.hsv_to_rgb(i / 20, 1.0, 1.0)) * 255
        assert np.abs(img[40, 40].astype(float) - expected).max() <= 1.0, f"edge {i}"
        np.testing.assert_array_equal(img[40, 20], (0, 0, 255))
        np.testing.assert_array_equal(img[40, 60], (0, 0, 255))
    # Width 2 at 512 covers 3 rows (OpenCV's thick line), width 4 at 1024 covers 5.
    hand = NAN21.copy()
    hand[0], hand[1] = [50.5, 100.5], [250.5, 100.5]
    assert covered(draw_openpose(None, None, hand, None, 512, 512)[:, 150]) == (99, 101)
    assert covered(draw_openpose(None, None, hand, None, 1024, 1024)[:, 150]) == (98, 102)
    # Hand point radius 4 at 512.
    img = draw_openpose(None, None, hand, None, 512, 512)
    assert covered(img[:, 50]) == (96, 104)


def test_face_dots():
    face = NAN68.copy()
    face[30] = [100.5, 120.5]
    for size, r in [(512, 3), (1024, 6)]:
        img = draw_openpose(None, None, None, face, size, size)
        np.testing.assert_array_equal(img[120, 100], (255, 255, 255))
        assert covered(img[:, 100]) == (120 - r, 120 + r)
        assert covered(img[120][:, None]) == (100 - r, 100 + r)
        assert set(np.unique(img)) == {0, 255}


def test_nan_points_not_drawn():
    assert not draw_openpose(NAN18, NAN21, NAN21, NAN68, 64, 48).any()
    assert draw_openpose(None, None, None, None, 64, 48).shape == (48, 64, 3)
    body = NAN18.copy()
    body[1] = [50.5, 100.5]
    body[2] = [250.5, np.nan]  # the limb needs both ends
    img = draw_openpose(body, None, None, None, 512, 512)
    assert covered(img[:, 50]) == (96, 104)
    assert not img[:, 60:].any()
    with pytest.raises(SkeletonError, match="left_hand"):
        draw_openpose(NAN18, np.zeros((20, 2)), None, None, 8, 8)


# ---- occlusion culling on a synthetic body: head sphere, box torso, a hand behind the torso ----

HEAD_C, HEAD_R = np.array([0.0, 1.6, 0.0]), 0.1


def _synthetic():
    head = trimesh.creation.icosphere(4, radius=HEAD_R)
    head.apply_translation(HEAD_C)
    torso = trimesh.creation.box((0.35, 0.5, 0.2))
    torso.apply_translation([0.0, 1.2, 0.0])
    mesh = trimesh.util.concatenate([head, torso])
    rng = np.random.default_rng(3)

    def on_head(dirs):
        dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        return HEAD_C + HEAD_R * 0.999 * dirs  # just inside the surface, as mesh vertices are

    body = np.zeros((18, 3))
    body[:, 1] = 1.2
    body[0] = on_head(np.array([[0.0, 0.0, 1.0]]))[0]                        # nose
    body[[14, 15]] = on_head(np.array([[-0.3, 0.3, 1.0], [0.3, 0.3, 1.0]]))  # eyes
    body[[16, 17]] = HEAD_C + [[-HEAD_R, 0, 0], [HEAD_R, 0, 0]]             # ears
    face = on_head(np.c_[rng.uniform(-0.5, 0.5, (68, 2)), np.ones(68)])
    left = np.array([0.1, 1.2, -0.35]) + rng.normal(0, 0.02, (21, 3))  # behind the torso
    right = np.array([-0.1, 1.2, 0.3]) + rng.normal(0, 0.02, (21, 3))  # in front of it
    kp = {"body": body, "left_hand": left, "right_hand": right, "face": face}
    return kp, np.asarray(mesh.vertices), np.asarray(mesh.faces)


def test_embree_engine_and_exact_distances():
    _, V, F = _synthetic()
    # trimesh itself picks Embree here (embreex installed), the engine our "embree" wraps directly.
    assert isinstance(trimesh.Trimesh(V, F, process=False).ray, trimesh.ray.ray_pyembree.RayMeshIntersector)
    culler = OcclusionCuller(V, F, engine="embree")
    # From 2 m in front, the head's front is 2 - r away (icosphere vertices lie on the sphere).
    d = culler.first_hit_distance(np.array([0.0, 1.6, 2.0]), np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]))
    assert d[0] == pytest.approx(2.0 - HEAD_R, abs=1e-5)
    assert d[1] == np.inf
    with pytest.raises(SkeletonError, match="faces"):
        OcclusionCuller(V, F + len(V))
    with pytest.raises(SkeletonError, match="engine"):
        OcclusionCuller(V, F, engine="optix")


def test_numba_engine_agrees_with_embree():
    kp, V, F = _synthetic()
    rng = np.random.default_rng(5)
    numba_c, embree_c = OcclusionCuller(V, F), OcclusionCuller(V, F, engine="embree")
    lo, hi = V.min(0) - 0.1, V.max(0) + 0.1
    pts = np.concatenate([rng.uniform(lo, hi, (300, 3))] + list(kp.values()))
    thr = rng.choice([0.02, 0.2], len(pts))
    thr[:10] = np.inf
    checked = hidden = 0
    for _ in range(30):
        d = rng.normal(size=3)
        centre = np.array([0.0, 1.3, 0.0]) + rng.uniform(0.4, 2.5) * d / np.linalg.norm(d)
        a, b = numba_c.visible(centre, pts, thr), embree_c.visible(centre, pts, thr)
        # Exclude the knife edge (hit within 1e-4 m of the threshold), where float32 Embree may round either way.
        dist = np.linalg.norm(pts - centre, axis=1)
        hit = embree_c.first_hit_distance(centre, (pts - centre) / dist[:, None])
        clear = np.abs(dist - hit - thr) > 1e-4
        np.testing.assert_array_equal(a[clear], b[clear])
        assert a[:10].all()
        checked += clear.sum()
        hidden += (~b[clear]).sum()
    assert hidden > 0.2 * checked  # the comparison covers plenty of hidden points too


@pytest.mark.parametrize("engine", ["numba", "embree"])
def test_front_keeps_face_back_culls_it_and_hand_behind_torso(engine):
    kp, V, F = _synthetic()
    culler = OcclusionCuller(V, F, engine=engine)
    target = (0.0, 1.3, 0.0)
    front = project_keypoints(kp, spherical_camera(2.0, 0.0, 90.0, 50.0, target, 256, 256), culler)
    back = project_keypoints(kp, spherical_camera(2.0, 180.0, 90.0, 50.0, target, 256, 256), culler)
    nan = {k: np.isnan(v).any(axis=1) for k, v in front.items()}
    assert not nan["body"].any()
    assert not nan["face"].any()
    assert nan["left_hand"].all()           # 0.35 m behind the torso's front, > 0.2
    assert not nan["right_hand"].any()
    nan = {k: np.isnan(v).any(axis=1) for k, v in back.items()}
    assert nan["body"][[0, 14, 15]].all()    # nose, eyes
    body_points = np.setdiff1d(np.arange(18), OPENPOSE_BODY18_FACE_POINTS)
    assert not nan["body"][body_points].any()  # body points are never culled
    assert nan["face"].all()
    assert not nan["left_hand"].any()        # now in front of the torso
    assert nan["right_hand"].all()
    # Without culling everything on screen is kept.
    cam = spherical_camera(2.0, 180.0, 90.0, 50.0, target, 256, 256)
    assert not any(np.isnan(v).any() for v in project_keypoints(kp, cam, None).values())
    # The drawn image agrees: the front view has white face dots, the back view none.
    img_front = skeleton_image(kp, V, F, spherical_camera(2.0, 0.0, 90.0, 50.0, target, 256, 256))
    img_back = skeleton_image(kp, V, F, cam, culler=culler)
    assert (img_front == 255).all(axis=-1).sum() > 100
    assert not (img_back == 255).all(axis=-1).any()


def test_points_behind_camera_or_off_screen_are_dropped():
    kp, V, F = _synthetic()
    cam = spherical_camera(0.5, 0.0, 90.0, 40.0, (0.0, 1.6, 0.0), 64, 64)  # face close-up
    uv = project_keypoints(kp, cam, None)
    assert np.isnan(uv["body"][[8, 9, 10, 11, 12, 13]]).all()  # hips/legs far below the frame
    assert np.isfinite(uv["body"][0]).all()
    cam_inside = spherical_camera(0.01, 0.0, 90.0, 40.0, (0.0, 1.2, 0.0), 64, 64)
    uv = project_keypoints({"body": kp["body"]}, cam_inside, None)
    assert np.isnan(uv["body"][0]).all()  # the nose is behind this camera


# ---- the same on the free body (the default body, via load_body_model) ----

@pytest.fixture(scope="module")
def free_body():
    import torch

    from dwg.train.body import load_body_model
    model = load_body_model()

    def pose(body_pose):
        with torch.no_grad():
            out = model(body_pose=torch.as_tensor(body_pose, dtype=torch.float32)[None])
        kp = {k: v[0].double().numpy() for k, v in out.keypoints.items()}
        return kp, out.vertices[0].double().numpy(), np.asarray(model.faces)
    return pose


def _hidden(uv):
    return {k: np.isnan(v).any(axis=1) for k, v in uv.items()}


def test_free_body_front_keeps_face_back_culls_it(free_body):
    kp, V, F = free_body(a_pose())
    assert len(F) > 10000
    culler = OcclusionCuller(V, F)
    target = 0.5 * (V.min(0) + V.max(0))
    front = _hidden(project_keypoints(kp, spherical_camera(2.4, 0.0, 90.0, 55.0, target, 512, 512), culler))
    back = _hidden(project_keypoints(kp, spherical_camera(2.4, 180.0, 90.0, 55.0, target, 512, 512), culler))
    assert not front["body"][[0, 14, 15]].any()      # nose and eyes seen from the front
    assert front["face"].mean() < 0.05
    assert not front["left_hand"].any() and not front["right_hand"].any()  # A-pose hands beside the hips
    assert back["body"][[0, 14, 15]].all()            # hidden from behind
    # All 51 inner landmarks go; a few jaw-contour points by the ears sit within 2 cm of the
    # silhouette seen from behind and may stay, as the threshold rule intends.
    assert back["face"][17:].all() and back["face"].mean() > 0.8
    assert not back["body"][np.setdiff1d(np.arange(18), OPENPOSE_BODY18_FACE_POINTS)].any()
    # A close face camera (face focus) keeps the whole face.
    face_cam = spherical_camera(0.7, 0.0, 90.0, 50.0, 0.5 * (kp["body"][16] + kp["body"][17]), 512, 512)
    assert _hidden(project_keypoints(kp, face_cam, culler))["face"].mean() < 0.05


def test_free_body_hand_behind_torso_culled_from_front(free_body):
    pose = a_pose().reshape(21, 3)
    pose[15] = [0.0, np.pi / 2, 0.0]   # left upper arm straight back
    pose[17] = [0.0, np.pi / 2, 0.0]   # left forearm folded across, behind the back
    kp, V, F = free_body(pose.reshape(63))
    assert kp["left_hand"][:, 2].max() < kp["body"][1, 2] - 0.15  # the hand really is behind the back
    culler = OcclusionCuller(V, F)
    target = 0.5 * (V.min(0) + V.max(0))
    front = _hidden(project_keypoints(kp, spherical_camera(2.4, 0.0, 90.0, 55.0, target, 512, 512), culler))
    back = _hidden(project_keypoints(kp, spherical_camera(2.4, 180.0, 90.0, 55.0, target, 512, 512), culler))
    assert front["left_hand"].mean() > 0.8
    assert not back["left_hand"].any()
    assert not front["right_hand"].any()
