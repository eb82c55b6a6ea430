"""The synthetic world: determinism, ground-truth consistency, classes, the written layout."""

import dataclasses
import hashlib
import json

import numpy as np
import pytest
from PIL import Image

from osp_model.classes import CLASS_NAMES, FREE
from osp_model.data import render as R
from osp_model.data.scene import GROUND_CLASSES, KEYFRAME_INTERVAL, VoxelGrid, make_scene, voxelize
from osp_model.data.world import (
    camera_time_offsets,
    generate_split,
    ground_truth,
    render_frame,
    scene_seed,
)
from osp_model.geometry import project_points, quaternion_to_matrix, rigid_transform
from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG, rig_arrays

from helpers.motion import moving_ego_scene

SCALE = 0.1  # 90 x 160 images
C_DRIVEABLE = CLASS_NAMES.index("driveable_surface")
FRAMES = 7  # keyframes 0 and 6, sweeps 1..5


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    out = tmp_path_factory.mktemp("world")
    info = generate_split(out, "mini", num_scenes=2, seed=7, scale=SCALE, frames_per_scene=FRAMES, workers=1)
    return out, info


@pytest.fixture(scope="module")
def frame():
    """All six cameras at the frame instant: surfaces in the image are where the ground truth is."""
    scene = make_scene(scene_seed(0, "train", 3), num_frames=1)
    return scene, render_frame(scene, 0, scale=0.15, exposure=False)


def _npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


# --------------------------------------------------------------------------- determinism


@pytest.mark.slow
def test_same_seed_same_bits_across_worker_counts(split, tmp_path):
    out, info = split
    info2 = generate_split(tmp_path, "mini", num_scenes=2, seed=7, scale=SCALE, frames_per_scene=FRAMES, workers=2)
    assert info.read_text() == info2.read_text()
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    jpgs = [f for f in files if f.suffix == ".jpg"]
    assert len(jpgs) == 2 * FRAMES * 6
    for f in jpgs:
        assert (out / f).read_bytes() == (tmp_path / f).read_bytes(), f
    for f in (f for f in files if f.suffix == ".npz"):
        a, b = _npz(out / f), _npz(tmp_path / f)
        # exact: the same numpy code on this machine per scene; the output is promised not to depend on workers
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a), f


def test_different_seed_differs():
    a, b = make_scene(1, 1), make_scene(2, 1)
    fa, fb = render_frame(a, 0, SCALE, with_gt=False), render_frame(b, 0, SCALE, with_gt=False)
    assert np.mean(fa.images != fb.images) > 0.3
    assert np.mean(fa.classes != fb.classes) > 0.2
    again = render_frame(make_scene(1, 1), 0, SCALE, with_gt=False)
    assert np.array_equal(fa.images, again.images) and np.array_equal(fa.depth, again.depth)


# --------------------------------------------------------------------------- consistency


def _pixel_hits(fr, scale):
    _, dirs, origins, cos = R._pixel_rays(scale)
    n, h, w = fr.classes.shape
    cam = np.repeat(np.arange(n), h * w)
    dist = np.where(np.isfinite(fr.depth), fr.depth / cos, np.inf).reshape(-1)
    return origins[cam], dirs, dist, fr.classes.reshape(-1)


@pytest.mark.slow  # several seconds of model work: `make test` runs it, `make test-fast` does not
def test_cameras_expose_at_their_own_time_and_cam2frame_places_them():
    """With the ego at 15 m/s the later cameras see the world from up to 0.6 m further on:
    surface points land in ground-truth voxels with cam2frame (the sensor2lidar of the infos),
    and visibly less often with the calibrated rig alone."""
    scene = moving_ego_scene()
    fr = render_frame(scene, 12, scale=0.15)
    offsets = camera_time_offsets()
    late = CAMERA_NAMES.index("CAM_FRONT_LEFT")
    moved = np.linalg.norm(fr.cam_ego2global[:, :3, 3] - fr.ego2global[None, :3, 3], axis=1)
    np.testing.assert_allclose(moved, [15.0 * offsets[c] * 1e-6 for c in CAMERA_NAMES], rtol=0.02, atol=1e-6)
    np.testing.assert_allclose(fr.cam2frame[0], fr.cam2ego[0], atol=1e-9)  # CAM_FRONT fires at the frame instant
    _, dirs, origins, cos = R._pixel_rays(0.15)
    n, h, w = fr.classes.shape
    occupied = fr.gt.semantics != FREE
    hits = {}
    for name, rig_to_frame in (
        ("cam2frame", fr.cam2frame @ np.linalg.inv(fr.cam2ego)),
        ("rig", np.eye(4)[None].repeat(n, 0)),
    ):
        sl = slice(late * h * w, (late + 1) * h * w)
        dist = np.where(np.isfinite(fr.depth[late]), fr.depth[late] / cos[late], np.inf).reshape(-1)
        fin = np.isfinite(dist) & (fr.classes[late].reshape(-1) != C_DRIVEABLE)  # objects and buildings
        m = rig_to_frame[late]
        pts = (origins[late] + dist[fin, None] * dirs[sl][fin]) @ m[:3, :3].T + m[:3, 3]
        idx, inside = fr.gt.grid.index(pts)
        hits[name] = float(np.mean(occupied[tuple(idx[inside].T)]))
    assert hits["cam2frame"] > 0.99 and hits["rig"] < hits["cam2frame"] - 0.05, hits
    still = render_frame(scene, 12, scale=0.15, exposure=False)
    np.testing.assert_allclose(still.cam2frame, still.cam2ego, atol=1e-9)
    assert not np.array_equal(still.images[late], fr.images[late]) and np.array_equal(still.images[0], fr.images[0])


def test_pixel_class_matches_voxel_of_its_surface(frame):
    _, fr = frame
    gt = fr.gt
    origins, dirs, dist, pcls = _pixel_hits(fr, 0.15)
    fin = np.isfinite(dist)
    pts = origins + np.where(fin, dist, 0)[:, None] * dirs
    idx, inside = gt.grid.index(pts)
    sel = fin & inside
    assert sel.sum() > 50_000
    vcls = gt.semantics[tuple(idx[sel].T)]
    # Voxelisation is conservative: the voxel around every seen surface point is occupied...
    assert np.mean(vcls != FREE) > 0.995
    # ...and has the pixel's class, up to voxel-boundary cases (measured 0.96-0.98).
    assert np.mean(vcls == pcls[sel]) > 0.95
    # Along the pixel's ray, the first occupied voxel (voxels fatten silhouettes by up to a
    # voxel, so grazing rays stop early): ground vs object almost always agrees.
    _, first = R.traverse(origins[sel], dirs[sel], gt.semantics != FREE, gt.grid)
    assert np.mean(first >= 0) > 0.995
    fcls = gt.semantics.reshape(-1)[first[first >= 0]]
    p = pcls[sel][first >= 0]
    ground = list(GROUND_CLASSES)
    assert np.mean(np.isin(fcls, ground) == np.isin(p, ground)) > 0.85  # measured 0.91-0.96
    assert np.mean(fcls == p) > 0.7  # measured 0.77-0.88


def test_depth_and_classes_are_coherent(frame):
    _, fr = frame
    sky = ~np.isfinite(fr.depth)
    assert np.all(fr.classes[sky] == FREE) and np.all(fr.classes[~sky] != FREE)
    assert 0.03 < sky.mean() < 0.6
    # Ground pixels lie on z = 0: their ray length matches the plane through the camera height.
    origins, dirs, dist, pcls = _pixel_hits(fr, 0.15)
    g = np.isin(pcls, list(GROUND_CLASSES)) & np.isfinite(dist)
    z = origins[g, 2] + dist[g] * dirs[g, 2]
    assert np.abs(z).max() < 1e-3


def _inside_some_frustum(points, margin):
    """Points within `margin` metres of some full-resolution camera frustum."""
    k, t, (h, w) = rig_arrays(1.0)
    proj = project_points(points, k, t, (h, w))
    f = k[:, 0, 0][:, None]
    z = proj.depth
    slack = f * margin / np.maximum(z - margin, 1e-3)  # pixels a point `margin` off the frustum can reach
    u, v = proj.uv[..., 0], proj.uv[..., 1]
    ok = (u > -slack) & (u < w + slack) & (v > -slack) & (v < h + slack) & (z > margin)
    return (ok | ((z > -margin) & (z <= margin))).any(0)


def test_mask_camera_only_inside_camera_frustums(frame):
    _, fr = frame
    gt = fr.gt
    centres = np.stack(
        np.meshgrid(*[gt.grid.lo[a] + (np.arange(n) + 0.5) * 0.4 for a, n in enumerate(gt.grid.dims)], indexing="ij"),
        -1,
    ).reshape(-1, 3)
    half_diag = 0.2 * np.sqrt(3) + 1e-6
    in_view = _inside_some_frustum(centres, half_diag)
    vis = gt.mask_camera.reshape(-1)
    assert 0.05 < vis.mean() < 0.6
    assert (~in_view).sum() > 2000  # the check has teeth: right above and below the ego
    assert not np.any(vis & ~in_view)


def test_masks_stop_at_the_first_occupied_voxel(frame):
    _, fr = frame
    gt = fr.gt
    occ = gt.semantics != FREE
    inner = occ.copy()
    inner[1:-1, 1:-1, 1:-1] &= (
        occ[:-2, 1:-1, 1:-1]
        & occ[2:, 1:-1, 1:-1]
        & occ[1:-1, :-2, 1:-1]
        & occ[1:-1, 2:, 1:-1]
        & occ[1:-1, 1:-1, :-2]
        & occ[1:-1, 1:-1, 2:]
    )
    inner[[0, -1]] = inner[:, [0, -1]] = False
    inner[:, :, [0, -1]] = False
    assert inner.sum() > 1000  # building interiors
    assert not np.any(gt.mask_camera & inner) and not np.any(gt.mask_lidar & inner)
    # The lidar's blind spot: ground 1.5 m beside it is below its lowest beam.
    (i, j, k), _ = gt.grid.index(np.array([0.94 + 1.0, 1.0, 0.0]))
    assert not gt.mask_lidar[i, j, k]
    assert gt.mask_lidar.mean() > 0.03 and np.mean(gt.mask_lidar != gt.mask_camera) > 0.02


@pytest.mark.slow
def test_wider_extent_contains_the_occ3d_box():
    scene = make_scene(11, 1)
    a, b = ground_truth(scene, 0), ground_truth(scene, 0, extent=160.0)
    assert b.semantics.shape == (400, 400, 16) and b.grid.scene_range == (-80.0, -80.0, -1.0, 80.0, 80.0, 5.4)
    # Same samples, and rays leave the centre square for good: the centre is identical.
    for key in ("semantics", "mask_camera", "mask_lidar"):
        assert np.array_equal(getattr(a, key), getattr(b, key)[100:300, 100:300]), key
    assert (b.semantics[:100] != FREE).sum() > 1000


# --------------------------------------------------------------------------- classes


@pytest.mark.slow  # several seconds of model work: `make test` runs it, `make test-fast` does not
def test_classes_present(split):
    # Every scene is built with all 17 classes near the ego's start...
    for i in range(4):
        assert len(make_scene(scene_seed(0, "train", i), 1).class_set()) == 17
    # ...and the written ground truth of a two-scene split shows (nearly) all of them.
    out, info = split
    seen = set()
    for s in json.loads(info.read_text())["infos"]:
        sem = _npz(out / s["occ_gt_path"])["semantics"]
        seen |= set(np.unique(sem).tolist())
    assert FREE in seen
    assert len(seen - {FREE}) >= 14


# --------------------------------------------------------------------------- layout


def test_written_layout(split):
    out, info_path = split
    data = json.loads(info_path.read_text())
    meta = data["metadata"]
    assert meta["seed"] == 7 and meta["scale"] == SCALE and meta["image_size"] == [90, 160]
    assert meta["version"] and meta["generator"] == "osp_model.data.world"
    assert json.loads((out / "world_mini.json").read_text())["frames_per_scene"] == FRAMES
    infos = data["infos"]
    assert len(infos) == 2 * 2  # two keyframes per scene
    assert len({s["token"] for s in infos}) == 4
    offsets = camera_time_offsets()
    order = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT"]
    assert [offsets[n] for n in order] == sorted(offsets.values()) and offsets["CAM_FRONT"] == 0
    assert max(offsets.values()) < 50_000
    l2e = None
    for s in infos:
        for key in (
            "token",
            "scene_name",
            "scene_token",
            "frame_idx",
            "timestamp",
            "prev",
            "next",
            "ego2global_translation",
            "ego2global_rotation",
            "lidar2ego_translation",
            "lidar2ego_rotation",
            "occ_gt_path",
            "cams",
        ):
            assert key in s, key
        assert s["occ_gt_path"] == f"gts/{s['scene_name']}/{s['token']}/labels.npz"
        gt = _npz(out / s["occ_gt_path"])
        assert sorted(gt) == ["mask_camera", "mask_lidar", "semantics"]
        for k, v in gt.items():
            assert v.dtype == np.uint8 and v.shape == (200, 200, 16), k
        assert gt["semantics"].max() <= FREE and set(np.unique(gt["mask_camera"])) <= {0, 1}
        assert abs(np.linalg.norm(s["ego2global_rotation"]) - 1) < 1e-9
        l2e = rigid_transform(s["lidar2ego_rotation"], s["lidar2ego_translation"])
        assert np.allclose(l2e[:3, 3], [0.94, 0.0, 1.84])
        assert sorted(s["cams"]) == sorted(CAMERA_NAMES)
        for name, c in s["cams"].items():
            assert c["type"] == name and c["data_path"].startswith(f"samples/{name}/")
            with Image.open(out / c["data_path"]) as im:
                assert im.size == (160, 90) and im.format == "JPEG"
            assert 0 <= c["timestamp"] - s["timestamp"] < 50_000
            k = np.asarray(c["cam_intrinsic"])
            assert np.allclose(k, NUSCENES_RIG[name].scaled(SCALE).intrinsics)
            s2e = rigid_transform(c["sensor2ego_rotation"], c["sensor2ego_translation"])
            assert np.allclose(s2e, NUSCENES_RIG[name].cam2ego, atol=1e-9)
            s2l = rigid_transform(np.asarray(c["sensor2lidar_rotation"]), c["sensor2lidar_translation"])
            # The camera at its exposure (its own ego pose) in the keyframe's ego frame.
            e2g = rigid_transform(s["ego2global_rotation"], s["ego2global_translation"])
            cam_e2g = rigid_transform(c["ego2global_rotation"], c["ego2global_translation"])
            assert np.allclose(l2e @ s2l, np.linalg.inv(e2g) @ cam_e2g @ s2e, atol=1e-9)
    # Keyframe chains, 2 Hz timestamps, sweeps in between.
    by_scene = {}
    for s in infos:
        by_scene.setdefault(s["scene_name"], []).append(s)
    assert len(by_scene) == 2 and len({v[0]["scene_token"] for v in by_scene.values()}) == 2
    for seq in by_scene.values():
        a, b = sorted(seq, key=lambda s: s["frame_idx"])
        assert (a["prev"], a["next"], b["prev"], b["next"]) == ("", b["token"], a["token"], "")
        assert b["timestamp"] - a["timestamp"] == 500_000
        assert len(b["sweeps"]) == KEYFRAME_INTERVAL - 1 and not a["sweeps"]
        for sw in b["sweeps"]:
            for name, c in sw["cams"].items():
                assert c["data_path"].startswith(f"sweeps/{name}/") and (out / c["data_path"]).is_file()
        # The ego moves along its lane, forward.
        ta, tb = np.array(a["ego2global_translation"]), np.array(b["ego2global_translation"])
        fwd = quaternion_to_matrix(a["ego2global_rotation"])[:, 0]
        assert (tb - ta) @ fwd >= 0 and np.linalg.norm(tb - ta) < 7.0


def test_cli_keyframes_only(tmp_path):
    from osp_ros.cli import main

    rc = main(
        [
            "world",
            "--out",
            str(tmp_path),
            "--scenes",
            "1",
            "--frames-per-scene",
            "1",
            "--scale",
            "0.1",
            "--seed",
            "3",
            "--split",
            "x",
            "--keyframes-only",
            "--save-maps",
        ]
    )
    assert rc == 0
    infos = json.loads((tmp_path / "infos_x.json").read_text())["infos"]
    assert len(infos) == 1 and not (tmp_path / "sweeps").exists()
    maps = _npz(tmp_path / "gts" / infos[0]["scene_name"] / infos[0]["token"] / "maps.npz")
    assert maps["classes"].shape == (6, 90, 160) and maps["depth"].dtype == np.float16
    # The stored maps are those of the stored image.
    scene = make_scene(scene_seed(3, "x", 0), 1)
    assert np.array_equal(maps["classes"], render_frame(scene, 0, 0.1, with_gt=False).classes)


def test_render_frame_api(frame):
    scene, fr = frame
    assert fr.images.shape == (6, 135, 240, 3) and fr.images.dtype == np.uint8
    assert fr.classes.shape == fr.depth.shape == (6, 135, 240)
    assert fr.is_keyframe and fr.gt.semantics.dtype == np.uint8 and fr.gt.mask_camera.dtype == bool
    assert np.allclose(fr.ego2global, scene.ego_pose(0)) and fr.intrinsics.shape == (6, 3, 3)
    with pytest.raises(ValueError, match="outside"):
        render_frame(scene, 5)
    assert VoxelGrid.occ3d().dims == (200, 200, 16)


def test_screen_rectangles_never_cut_off_a_primitive(monkeypatch):
    """Culling by projected rectangles gives exactly the image of brute-force ray casting."""
    scene = make_scene(scene_seed(0, "train", 1), 1)
    ego = scene.ego_pose(0)
    prims = scene.primitives_at(0).transformed(np.linalg.inv(ego))
    fast = R.render(prims, scene.road, ego, 0.06)
    _, h, w, _ = fast.images.shape

    def full(p, k, t, hw):
        return np.broadcast_to(np.array([0, 0, w, h]), (len(k), len(p), 4))

    monkeypatch.setattr(R, "_screen_rects", full)
    slow = R.render(prims, scene.road, ego, 0.06)
    assert np.array_equal(fast.prim, slow.prim) and np.array_equal(fast.images, slow.images)
    assert len(np.unique(fast.prim)) > 50


def test_flat_ground_in_view_is_all_visible():
    """With nothing on it, every ground voxel a camera frames is camera-visible, also far out
    where the fixed-step camera rays alone would leave stripes."""
    from osp_model.data.scene import VoxelGrid
    from osp_model.data.world import visible_occupied
    from osp_model.geometry import project_points
    from osp_model.pois import grid_centers
    from osp_model.rig import rig_arrays

    grid = VoxelGrid.occ3d()
    occupied = np.zeros(grid.dims, bool)
    occupied[:, :, 2] = True  # the layer holding z = 0
    vis = visible_occupied(occupied, grid)
    centres = grid_centers().reshape(*grid.dims, 3)[:, :, 2]
    k, t, hw = rig_arrays(1.0)
    framed = project_points(centres.reshape(-1, 3), k, t, hw).hit.any(0).reshape(grid.dims[:2])
    dist = np.hypot(centres[..., 0], centres[..., 1])
    ring = framed & (dist > 8) & (dist < 38)
    assert ring.sum() > 20000
    assert vis[:, :, 2][ring].mean() > 0.995
    assert not vis[:, :, [0, 1, 3]].any()  # only occupied voxels are returned


def _rounded(v):
    """Floats to 1e-4 (0.1 mm, 1e-4 rad): the scene's positions and angles go through sin, cos
    and arctan, whose last bit differs between numpy's SIMD paths (CPU families) and libms, so
    the digest rounds them; a change of the random stream moves them far more than that."""
    if isinstance(v, np.ndarray):
        return np.round(v, 4) + 0.0 if v.dtype.kind == "f" else v  # + 0.0: no -0.0
    if isinstance(v, float):
        return round(v, 4) + 0.0
    if isinstance(v, tuple | list):
        return type(v)(_rounded(x) for x in v)
    return v


def _scene_digest(seed: int) -> str:
    """A hash of everything make_scene returns: parts, objects, motion, road, ego."""
    sc = make_scene(seed, 120)
    h = hashlib.sha256()
    p = sc.parts
    arrays = (p.kind, p.center, p.half, p.yaw, p.cls, p.color, p.pattern, p.seed)
    for a in (*arrays, sc.part_object, sc.obj_pose, sc.obj_track, sc.obj_moving):
        a = _rounded(np.ascontiguousarray(a))
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update(repr(_rounded(dataclasses.astuple(sc.road))).encode())
    h.update(repr(_rounded(sc.ego_track)).encode())
    h.update(repr(_rounded(sorted(sc.info.items()))).encode())
    return h.hexdigest()[:16]


# The order of the random draws is the generator's contract (same seed, same scene, same data
# sets). Recorded with the floats rounded (`_rounded`), from the same scenes as the unrounded
# digests recorded before make_scene was split into one function per section; a 1-ulp change
# of every sin/cos/arctan result leaves them, one more draw changes them. A deliberate change
# to the generator changes these; update them with it.
SCENE_DIGESTS = {
    0: "2738966ca64057ee",
    1: "504a143990f0685a",
    7: "799675190a05286e",
    4242: "67cc7067ed0656b7",
    2**40 + 3: "7993f7695c74cb2f",
}


def test_scene_generation_keeps_its_random_stream():
    assert {s: _scene_digest(s) for s in SCENE_DIGESTS} == SCENE_DIGESTS


def _lane_ahead_near_face(scene) -> float:
    """x (m, ego frame) of the first obstacle voxel straight ahead of the ego at frame 0, 1 m up."""
    grid = VoxelGrid.occ3d(80.0)
    pose = scene.ego_pose(0)
    sem = voxelize(scene.primitives_at(0).transformed(np.linalg.inv(pose)), scene.road, pose, grid)
    lo, v = np.asarray(grid.scene_range[:3]), grid.voxel_size
    j, k = int((0.0 - lo[1]) // v), int((1.0 - lo[2]) // v)
    column = sem[:, j, k]
    ahead = [
        i for i in range(len(column)) if lo[0] + i * v >= 0 and column[i] != FREE and column[i] not in GROUND_CLASSES
    ]
    return float(lo[0] + ahead[0] * v)


def test_the_gap_ahead_of_the_ego_is_drawn_and_the_rest_of_the_scene_stays():
    default = make_scene(7, 1)
    assert 13.6 <= _lane_ahead_near_face(default) <= 14.4  # EGO_GAP, the scene of every world so far
    for gap in (6.0, 10.0):  # near: straight ahead stays in the lane as the road bends
        scene = make_scene(7, 1, ego_gap=(gap, gap))
        assert gap - 0.4 <= _lane_ahead_near_face(scene) <= gap + 0.4
        assert scene.road == default.road and np.array_equal(scene.ego_track, default.ego_track)
    drawn = [_lane_ahead_near_face(make_scene(s, 1, ego_gap=(5.0, 12.0))) for s in range(4)]
    assert all(4.6 <= g for g in drawn) and max(drawn) - min(drawn) > 1.0
    with pytest.raises(ValueError, match="ego_gap"):
        make_scene(7, 1, ego_gap=(10.0, 5.0))


def test_cli_ego_gap_is_recorded_and_checked(tmp_path, capsys):
    from osp_ros.cli import main

    args = ["world", "--out", str(tmp_path), "--scenes", "1", "--frames-per-scene", "1", "--scale", "0.05"]
    assert main([*args, "--seed", "3", "--ego-gap", "7", "7"]) == 0
    meta = json.loads((tmp_path / "infos_train.json").read_text())["metadata"]
    assert meta["ego_gap"] == [7.0, 7.0]
    gt = np.load(tmp_path / json.loads((tmp_path / "infos_train.json").read_text())["infos"][0]["occ_gt_path"])
    scene = make_scene(scene_seed(3, "train", 0), 1, ego_gap=(7.0, 7.0))
    assert np.array_equal(gt["semantics"], ground_truth(scene, 0).semantics)  # the scene with that gap
    assert main([*args, "--ego-gap", "9", "3"]) == 2
    assert "--ego-gap needs 0 <= LO <= HI, got 9 3" in capsys.readouterr().err
