"""osp_ros.pipeline on synthetic images with a small random model: same labels as a direct
model call, filtering, queries from the cache, degraded mode, failures that leave it alive.

The model is a narrower, lower-resolution sibling of the `tiny` preset so that the many
encodes here stay cheap on two shared cores; the pipeline reads everything it needs from
model.cfg, and test_node.py runs the real `tiny` preset end to end.
"""

from __future__ import annotations

import array
import itertools
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import CompressedImage

from osp_model import fused_attention
from osp_model.classes import FREE
from osp_model.geometry import Cameras, project_points
from osp_model.model import OSP
from osp_model.pois import box_points
from osp_model.preprocess import prepare_images
from osp_model.rig import CAMERA_NAMES
from osp_ros import assembly
from osp_ros.calibration import YamlExtrinsics
from osp_ros.conversions import IMAGE_ENCODINGS, rgb_to_compressed_msg, rgb_to_image_msg
from osp_ros.params import DEFAULTS
from osp_ros.pipeline import UNOBSERVED, OccupancyPipeline, PipelineError
from osp_ros.poi_params import parse_poi_params
from osp_ros.sync import Frame, FrameSet

from helpers.frames import render, rig
from helpers.model import SMALL, balance_free
from helpers.strategies import CASES, names_one_of, raises_exactly
from helpers.timing import scaled
from helpers.tolerance import near_frustum_edge

REPO = Path(__file__).resolve().parents[1]
BOX = [-12.0, -12.0, -1.0, 12.0, 12.0, 2.2]
VOXEL = 0.8
S = 1_000_000_000

# The pipeline and the by-hand calls (`direct`, cached across tests; `model.predict`) run the
# same ops on the same inputs with one torch thread count (no test here changes it), so their
# results compare exactly; the frustum tests, torch's or compiled, agree on the PoIs, none
# being near an image edge (checked in `_direct`).
torch.set_num_threads(2)


def make_model(seed: int = 0) -> OSP:
    """A random small model whose free logit is shifted so that about half the points are free."""
    torch.manual_seed(seed)
    model = OSP(SMALL).eval()
    k, t, size = rig()
    imgs = [render(i, 0, size) for i in range(6)]
    balance_free(model, imgs, k, t, box_points(BOX, VOXEL))
    return model


@pytest.fixture(scope="module")
def model() -> OSP:
    return make_model()


@pytest.fixture(scope="module")
def extrinsics() -> YamlExtrinsics:
    return YamlExtrinsics(REPO / "config" / "calibration_nuscenes.yaml")


def new_pipeline(model, extrinsics, cameras=CAMERA_NAMES, **kw) -> OccupancyPipeline:
    kw.setdefault("pois", box_points(BOX, VOXEL))
    pipe = OccupancyPipeline(model, extrinsics, cameras, **kw)
    k, _, size = rig()
    for i, cam in enumerate(CAMERA_NAMES):
        if cam in cameras:
            pipe.set_intrinsics(cam, k[i], size)
    return pipe


def frame_set(frame: int, stamp_ns: int, cameras=CAMERA_NAMES, payload="array") -> FrameSet:
    _, _, size = rig()
    frames = {}
    for i, cam in enumerate(CAMERA_NAMES):
        if cam not in cameras:
            continue
        img = render(i, frame, size)
        if payload == "jpeg":
            img = rgb_to_compressed_msg(img, "jpeg", 90)
        elif payload == "raw":
            img = rgb_to_image_msg(img, encoding="bgr8")
        frames[cam] = Frame(cam, stamp_ns, img)
    return FrameSet(stamp_ns, frames)


_DIRECT: dict = {}


def direct(model, frame: int, cameras=CAMERA_NAMES):
    """The model called by hand on the same images: (points seen, labels, confidence, memory, seen)."""
    key = (id(model), frame, tuple(cameras))
    if key not in _DIRECT:
        _DIRECT[key] = _direct(model, frame, cameras)
    return _DIRECT[key]


def _direct(model, frame: int, cameras):
    k, t, size = rig()
    idx = [CAMERA_NAMES.index(c) for c in cameras]
    x, km = prepare_images([render(i, frame, size) for i in idx], [k[i] for i in idx], model.cfg)
    cams = Cameras.from_numpy(km.numpy(), t[idx], model.cfg.image_size)
    with torch.inference_mode():
        mem = model.encode(x[None], cams)
    pts = box_points(BOX, VOXEL)
    seen = project_points(torch.as_tensor(pts), cams.intrinsics[0], cams.cam2ego[0], cams.image_size).hit.any(0).numpy()
    # The pipeline's observed mask is the compiled frustum test where the extension is: exact
    # comparisons of its points with these hold as no PoI is within 1e-3 px of an image edge
    # (the nearest is 0.02 px away; the two tests' float32 rounding moves points < 1e-4 px).
    assert not near_frustum_edge(pts, cams.intrinsics[0], cams.cam2ego[0], cams.image_size).any()
    pred = model.predict(mem, pts[seen])
    return pts[seen], pred.labels.numpy(), pred.confidence.numpy(), mem, seen


def test_process_equals_a_direct_model_call_and_drops_free(model, extrinsics) -> None:
    pipe = new_pipeline(model, extrinsics)
    res = pipe.process(frame_set(0, 5 * S))
    pts, labels, conf, _, seen = direct(model, 0)
    free = labels == FREE
    assert 0 < free.sum() < len(labels)  # the check below means something
    np.testing.assert_array_equal(res.xyz, pts[~free])
    np.testing.assert_array_equal(res.label, labels[~free].astype(np.uint8))
    np.testing.assert_array_equal(res.confidence, conf[~free])
    assert res.label.dtype == np.uint8 and res.xyz.dtype == np.float32 and res.rgb.shape == (len(res.xyz), 3)
    assert res.num_pois == len(seen) and res.num_observed == int(seen.sum())
    assert res.cameras == CAMERA_NAMES and res.missing == () and not res.degraded
    assert set(res.timings) == {"decode_images", "encode", "decode_points", "pack"}
    assert res.stamp_ns == 5 * S and pipe.cached_stamps() == [5 * S]


def test_the_pois_camera_only_work_is_planned_once_and_kept_between_sets(model, extrinsics, monkeypatch) -> None:
    plans = []
    real = model.plan_points

    def plan_points(*a, **kw):
        plans.append(real(*a, **kw))
        return plans[-1]

    monkeypatch.setattr(model, "plan_points", plan_points)
    pipe = new_pipeline(model, extrinsics)
    results = [pipe.process(frame_set(f, (f + 1) * S)) for f in (0, 1)]
    assert len(plans) == 1 and len(plans[0]) == results[0].num_observed  # the second set reused it
    bare = new_pipeline(model, extrinsics, plan_max_points=0)  # above the limit: no plan
    for f, res in zip((0, 1), results, strict=True):
        pts, labels, conf, _, _ = direct(model, f)
        keep = labels != FREE
        np.testing.assert_array_equal(res.label, labels[keep].astype(np.uint8))
        np.testing.assert_array_equal(res.confidence, conf[keep])
        other = bare.process(frame_set(f, (f + 1) * S))
        np.testing.assert_array_equal(other.confidence, res.confidence)
    assert len(plans) == 1
    pipe.set_pois(box_points(BOX, 2 * VOXEL))  # new PoIs: a new plan
    pipe.process(frame_set(0, 3 * S))
    assert len(plans) == 2 and len(plans[1]) < len(plans[0])
    # The node's parameter reaches the pipeline; a negative bound is refused.
    values = dict(DEFAULTS, **{"model.plan_max_points": 0})
    assert assembly.build_pipeline(values, model, extrinsics, motion=None).plan_max_points == 0
    with pytest.raises(ValueError, match="plan_max_points must be >= 0, got -1"):
        new_pipeline(model, extrinsics, plan_max_points=-1)


def test_jpeg_and_raw_messages_decode_to_the_same_prediction_path(model, extrinsics) -> None:
    pipe = new_pipeline(model, extrinsics, publish_free=True)
    raw = pipe.process(frame_set(1, 1 * S, payload="raw"))
    arr = pipe.process(frame_set(1, 2 * S, payload="array"))
    np.testing.assert_array_equal(raw.label, arr.label)  # bgr8 messages are converted exactly
    jpg = pipe.process(frame_set(1, 3 * S, payload="jpeg"))
    assert len(jpg.label) == len(arr.label)  # lossy, so labels may differ a little
    assert (jpg.label == arr.label).mean() > 0.5


def test_cameras_decode_on_threads_with_the_results_of_one(model, extrinsics, monkeypatch) -> None:
    import osp_ros.pipeline as pipeline_module

    names: list[str] = []
    real = pipeline_module.prepare_image

    def recording(*args, **kwargs):
        names.append(threading.current_thread().name)
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline_module, "prepare_image", recording)
    fs = frame_set(2, S, payload="jpeg")
    broken = fs.frames["CAM_BACK"].payload
    broken.data = broken.data[:100]  # a bad camera among good ones: still reported, in order
    results = {}
    for n in (1, 2):
        names.clear()
        results[n] = new_pipeline(model, extrinsics, publish_free=True, decode_threads=n).process(fs)
        workers = {name.startswith("osp-decode") for name in names}
        assert workers == ({False} if n == 1 else {True}) and len(names) == 5
    one, two = results[1], results[2]
    assert one.cameras == two.cameras == tuple(c for c in CAMERA_NAMES if c != "CAM_BACK")
    assert list(two.camera_errors) == ["CAM_BACK"] and two.camera_errors == one.camera_errors
    # Exact on purpose: decoding and resizing are per pixel, so the model gets the same input
    # tensors, and it runs in this process with torch's thread count unchanged (the decode
    # threads are separate), so the same kernels reduce in the same order. Torch's own thread
    # count is held fixed: across thread counts its reductions may differ in the last bits.
    np.testing.assert_array_equal(one.xyz, two.xyz)
    np.testing.assert_array_equal(one.label, two.label)
    np.testing.assert_array_equal(one.confidence, two.confidence)
    with pytest.raises(ValueError, match="decode_threads"):
        new_pipeline(model, extrinsics, decode_threads=0)


def test_publish_free_and_min_confidence(model, extrinsics) -> None:
    pipe = new_pipeline(model, extrinsics, publish_free=True)
    res = pipe.process(frame_set(0, 1 * S))
    _, labels, conf, _, seen = direct(model, 0)
    assert len(res.label) == int(seen.sum()) and (res.label == FREE).sum() == (labels == FREE).sum()
    t = float(np.median(conf))
    pipe.configure(min_confidence=t, publish_free=False)
    res = pipe.process(frame_set(0, 2 * S))
    keep = (labels != FREE) & (conf >= t)
    assert 0 < keep.sum() < (labels != FREE).sum()
    np.testing.assert_array_equal(res.label, labels[keep])
    assert res.confidence.min() >= t


def test_gated_inference_setting_reaches_the_model(model, extrinsics) -> None:
    pipe = new_pipeline(model, extrinsics, publish_free=True, confidence_threshold=1e-6)
    res = pipe.process(frame_set(0, 1 * S))
    assert res.work_fraction == pytest.approx(1 / model.cfg.num_layers)  # every point leaves after layer 1
    pipe.configure(confidence_threshold=None)
    assert pipe.process(frame_set(0, 2 * S)).work_fraction == 1.0
    with pytest.raises(ValueError, match="confidence_threshold"):
        pipe.configure(confidence_threshold=0.0)


def test_query_uses_the_nearest_cached_frame_and_the_cache_evicts(model, extrinsics) -> None:
    pipe = new_pipeline(model, extrinsics, cache_frames=2)
    for i in range(3):
        pipe.process(frame_set(i, (i + 1) * S))
    assert pipe.cached_stamps() == [2 * S, 3 * S]  # frame at 1 s evicted
    rng = np.random.default_rng(0)
    q = rng.uniform(-15, 15, (300, 3)).astype(np.float32)
    q[:, 2] = rng.uniform(-1, 3, 300)
    q[0] = (0.0, 0.0, 30.0)  # straight up: no camera sees it
    res = pipe.query(q, stamp_ns=int(2.2 * S))
    assert res.frame_stamp_ns == 2 * S
    _, _, _, mem, _ = direct(model, 1)
    seen = (
        project_points(torch.as_tensor(q), mem.cameras.intrinsics[0], mem.cameras.cam2ego[0], mem.cameras.image_size)
        .hit.any(0)
        .numpy()
    )
    assert not seen[0] and seen.sum() > 100
    # exact below: the same predict on the same memory, and no query point near an image edge
    # where the pipeline's frustum test (compiled where the extension is) could differ from torch's
    assert not near_frustum_edge(q, mem.cameras.intrinsics[0], mem.cameras.cam2ego[0], mem.cameras.image_size).any()
    ref = model.predict(mem, q[seen])
    np.testing.assert_array_equal(res.labels[seen], ref.labels.numpy())
    np.testing.assert_array_equal(res.confidence[seen], ref.confidence.numpy())
    assert (res.labels[~seen] == UNOBSERVED).all() and (res.confidence[~seen] == 0).all()
    np.testing.assert_array_equal(res.observed, seen)
    assert pipe.query(q, stamp_ns=0).frame_stamp_ns == 3 * S  # 0 = latest
    assert pipe.query(q, stamp_ns=1 * S).frame_stamp_ns == 2 * S  # nearest, no tolerance
    with pytest.raises(PipelineError, match="no cached frame within 0.5 s of stamp 1.000000000 s"):
        pipe.query(q, stamp_ns=1 * S, tolerance_ns=S // 2)
    pipe.configure(cache_frames=1)
    assert pipe.cached_stamps() == [3 * S]


def test_query_before_any_frame_and_bad_points_fail_cleanly(model, extrinsics) -> None:
    pipe = new_pipeline(model, extrinsics)
    with pytest.raises(PipelineError, match="no frame has been predicted yet"):
        pipe.query(np.zeros((1, 3), np.float32))
    pipe.process(frame_set(0, S))
    with pytest.raises(PipelineError, match="NaN or Inf"):
        pipe.query(np.array([[0.0, np.nan, 0.0]], np.float32))
    with pytest.raises(PipelineError, match=r"\(P, 3\)"):
        pipe.query(np.zeros((4, 2), np.float32))


def test_time_going_back_clears_the_cache(model, extrinsics) -> None:
    pipe = new_pipeline(model, extrinsics)
    pipe.process(frame_set(0, 100 * S))
    pipe.process(frame_set(1, 101 * S))
    pipe.process(frame_set(2, 3 * S))  # the bag looped
    assert pipe.cached_stamps() == [3 * S]


def test_degraded_mode_runs_on_five_cameras_and_publishes_only_what_they_see(model, extrinsics) -> None:
    five = tuple(c for c in CAMERA_NAMES if c != "CAM_BACK")
    pipe = new_pipeline(model, extrinsics, publish_free=True)
    res = pipe.process(frame_set(0, S, cameras=five))
    assert res.cameras == five and res.missing == ("CAM_BACK",) and res.degraded
    assert res.camera_errors == {}  # absent from the set, not broken
    pts, labels, conf, mem, seen5 = direct(model, 0, cameras=five)
    assert mem.cameras.num_cams == 5
    np.testing.assert_array_equal(res.xyz, pts)
    np.testing.assert_array_equal(res.label, labels)
    # The points only CAM_BACK sees are gone: fewer than with six cameras, none behind the car.
    _, _, _, _, seen6 = direct(model, 0)
    assert seen5.sum() < seen6.sum()
    k, t, size = rig()
    back = CAMERA_NAMES.index("CAM_BACK")
    only_back = seen6 & ~seen5
    hit_back = project_points(
        box_points(BOX, VOXEL).astype(np.float64), k[back : back + 1], t[back : back + 1], size
    ).hit[0]
    assert only_back.sum() > 0 and hit_back[only_back].all()
    cached = pipe.query(box_points(BOX, VOXEL), 0)
    np.testing.assert_array_equal(cached.observed, seen5)


def test_bad_images_and_missing_camera_info_leave_the_camera_out(model, extrinsics) -> None:
    cams = CAMERA_NAMES
    pipe = new_pipeline(model, extrinsics, cameras=cams)
    pipe2 = OccupancyPipeline(model, extrinsics, cams, pois=box_points(BOX, VOXEL))  # no intrinsics at all
    fs = frame_set(0, S, payload="jpeg")
    broken = fs.frames["CAM_FRONT_LEFT"].payload
    broken.data = broken.data[: len(broken.data) // 3]  # truncated JPEG
    wrong_size = Frame("CAM_BACK_LEFT", S, np.zeros((90, 160, 3), np.uint8))
    frames = dict(fs.frames, CAM_BACK_LEFT=wrong_size)
    res = pipe.process(FrameSet(S, frames))
    assert set(res.camera_errors) == {"CAM_FRONT_LEFT", "CAM_BACK_LEFT"}
    assert res.camera_errors["CAM_FRONT_LEFT"].startswith("bad image: compressed image")
    assert "truncated or corrupt" in res.camera_errors["CAM_FRONT_LEFT"]
    assert res.camera_errors["CAM_BACK_LEFT"] == "bad image: it is 160x90 but its CameraInfo says 320x180"
    assert set(res.missing) == {"CAM_FRONT_LEFT", "CAM_BACK_LEFT"} and len(res.cameras) == 4
    with pytest.raises(PipelineError, match="0 usable camera.*CAM_FRONT: no CameraInfo received"):
        pipe2.process(fs)


def test_min_cameras(model, extrinsics) -> None:
    pipe = new_pipeline(model, extrinsics, min_cameras=3)
    with pytest.raises(PipelineError, match="2 usable camera\\(s\\), need 3"):
        pipe.process(frame_set(0, S, cameras=("CAM_FRONT", "CAM_BACK")))
    assert pipe.process(frame_set(0, S, cameras=("CAM_FRONT", "CAM_BACK", "CAM_FRONT_LEFT"))).cameras == (
        "CAM_FRONT",
        "CAM_FRONT_LEFT",
        "CAM_BACK",
    )


def test_model_exceptions_fail_the_call_and_the_pipeline_lives_on(model, extrinsics, monkeypatch) -> None:
    pipe = new_pipeline(model, extrinsics)
    real_predict, real_encode = model.predict, model.encode
    calls = {"n": 0}

    def failing_predict(*a, **kw):
        calls["n"] += 1
        raise RuntimeError("DefaultCPUAllocator: not enough memory: you tried to allocate 99 GB")

    monkeypatch.setattr(model, "predict", failing_predict)
    with pytest.raises(PipelineError, match="model.predict failed on .* points: RuntimeError: DefaultCPUAllocator"):
        pipe.process(frame_set(0, S))
    with pytest.raises(PipelineError, match="query of .* points failed: RuntimeError"):
        pipe.query(box_points(BOX, VOXEL), 0)  # the frame was encoded and cached before predict failed
    monkeypatch.setattr(model, "predict", real_predict)
    monkeypatch.setattr(model, "encode", lambda *a, **kw: (_ for _ in ()).throw(MemoryError()))
    with pytest.raises(PipelineError, match="model.encode failed: MemoryError"):
        pipe.process(frame_set(1, 2 * S))
    monkeypatch.setattr(model, "encode", real_encode)
    res = pipe.process(frame_set(0, 3 * S))
    pts, labels, _, _, _ = direct(model, 0)
    np.testing.assert_array_equal(res.label, labels[labels != FREE])
    assert calls["n"] == 2


def test_pois_visible_grid_is_built_once_intrinsics_are_known(model, extrinsics) -> None:
    spec = parse_poi_params(
        {
            "pois.mode": "visible_grid",
            "pois.range": BOX,
            "pois.voxel_size": VOXEL,
            "pois.boxes": [],
            "pois.points": [],
            "pois.max_points": 10**6,
        }
    )
    pipe = OccupancyPipeline(model, extrinsics, CAMERA_NAMES, pois=spec)
    assert pipe.pois is None
    k, _, size = rig()
    pipe.set_intrinsics("CAM_FRONT", k[0], size)
    front_only = pipe.pois
    assert front_only is not None and 0 < len(front_only)
    for i, cam in enumerate(CAMERA_NAMES):
        pipe.set_intrinsics(cam, k[i], size)
    assert len(pipe.pois) > len(front_only)
    assert pipe.set_intrinsics("CAM_FRONT", k[0], size) is False  # unchanged: nothing rebuilt


def test_a_query_runs_while_a_frame_is_processed(model, extrinsics) -> None:
    pipe = new_pipeline(model, extrinsics)
    pipe.process(frame_set(0, S))
    q = box_points([0.0, -4.0, 0.0, 8.0, 4.0, 0.8], VOXEL)
    expected = pipe.query(q, 0).labels
    errors: list[BaseException] = []

    def worker() -> None:
        try:
            pipe.process(frame_set(1, 2 * S))
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    t = threading.Thread(target=worker)
    t.start()
    got = pipe.query(q, S)
    t.join(timeout=scaled(60))
    assert not errors and not t.is_alive()
    np.testing.assert_array_equal(got.labels, expected)
    assert got.frame_stamp_ns == S and pipe.cached_stamps() == [S, 2 * S]


# -- bad input, frames and intrinsics: generated cases (hypothesis; helpers/strategies.py) ----------

CAMS = ("CAM_FRONT", "CAM_BACK")
_K, _, _SIZE = rig()


def _compressed(data: bytes, fmt: str = "jpeg") -> CompressedImage:
    return CompressedImage(format=fmt, data=array.array("B", data))


Q = box_points([-8.0, -4.0, -0.6, 8.0, 4.0, 1.0], VOXEL)  # query points around the car


def _good_rgb(cam: str) -> np.ndarray:
    return render(CAMERA_NAMES.index(cam), 0, _SIZE)


def _good_set(stamp: int, cams=CAMS) -> FrameSet:
    return FrameSet(stamp, {c: Frame(c, stamp, _good_rgb(c)) for c in cams})


@pytest.fixture(scope="module")
def reference(model, extrinsics) -> dict:
    """(labels, xyz) of good frames for each camera subset, from a pipeline that saw nothing bad."""
    pipe = new_pipeline(model, extrinsics, cameras=CAMS)
    out = {}
    for i, cams in enumerate([("CAM_FRONT",), ("CAM_BACK",), CAMS]):
        res = pipe.process(_good_set((i + 1) * S, cams))
        out[cams] = (res.label, res.xyz)
    return out


@st.composite
def bad_payloads(draw, cam: str):
    """(payload, words its camera error must contain)."""
    h, w = _SIZE
    kind = draw(
        st.sampled_from(
            [
                "size_raw",
                "size_array",
                "size_png",
                "array",
                "encoding",
                "step",
                "data",
                "jpeg_cut",
                "garbage",
                "empty",
                "object",
            ]
        )
    )
    if kind.startswith("size"):
        sh, sw = draw(st.tuples(st.integers(1, 24), st.integers(1, 24)))
        payload = render(CAMERA_NAMES.index(cam), 0, (sh, sw))
        if kind == "size_raw":
            payload = rgb_to_image_msg(payload, encoding=draw(st.sampled_from(["rgb8", "bgra8", "bgr8"])))
        elif kind == "size_png":
            payload = rgb_to_compressed_msg(payload, "png")
        return payload, [f"bad image: it is {sw}x{sh} but its CameraInfo says {w}x{h}"]
    if kind == "array":
        shape, dtype = draw(
            st.sampled_from(
                [
                    ((h, w), np.uint8),
                    ((h, w, 4), np.uint8),
                    ((h, w, 3), np.float32),
                    ((h, w, 3), np.uint16),
                    ((3,), np.uint8),
                ]
            )
        )
        return np.zeros(shape, dtype), ["image array must be (H, W, 3) uint8"]
    msg = rgb_to_image_msg(_good_rgb(cam))
    if kind == "encoding":
        msg.encoding = draw(st.text(max_size=6).filter(lambda e: e.strip().lower() not in IMAGE_ENCODINGS))
        return msg, ["unsupported image encoding"]
    if kind == "step":
        msg.step = draw(st.integers(0, w * 3 - 1))
        return msg, ["is smaller than width * channels"]
    if kind == "data":
        msg.data = msg.data[: draw(st.integers(0, h * w * 3 - 1))]
        return msg, ["fewer than height * step"]
    if kind == "jpeg_cut":
        full = rgb_to_compressed_msg(_good_rgb(cam), "jpeg", 90)
        full.data = full.data[: draw(st.integers(1, len(full.data) - 3))]
        return full, ["truncated or corrupt", "is not a JPEG/PNG image"]
    if kind == "garbage":
        data = draw(st.binary(min_size=1, max_size=64).filter(lambda b: not b.startswith((b"\xff\xd8", b"\x89PNG"))))
        return _compressed(data), ["is not a JPEG/PNG image"]
    if kind == "empty":
        return CompressedImage(format="png"), ["has no data"]
    obj = draw(st.sampled_from([None, 42, "image.jpg", b"\xff\xd8", [1, 2, 3]]))
    return obj, [f"cannot read an image from a {type(obj).__name__}"]


@pytest.fixture(scope="module")
def frame_pipes(model, extrinsics) -> dict:
    both = new_pipeline(model, extrinsics, cameras=CAMS)
    front_info_only = OccupancyPipeline(model, extrinsics, CAMS, pois=box_points(BOX, VOXEL))
    front_info_only.set_intrinsics("CAM_FRONT", _K[0], _SIZE)  # CAM_BACK's CameraInfo never arrives
    return {"both": both, "front_info_only": front_info_only, "stamp": itertools.count(100)}


@pytest.mark.slow  # hundreds of frames through the pipeline: `make test` runs it, `make test-fast` does not
@settings(max_examples=80, **CASES)
@given(st.data())
def test_pipeline_leaves_out_bad_cameras(frame_pipes, reference, data) -> None:
    """A camera with a bad image (any of the kinds above, or an image of another size than its
    CameraInfo) or without CameraInfo is left out with the reason; the frame runs with the
    others and equals a frame of those cameras alone; with none left it fails with
    PipelineError naming every camera's reason, and the next good frame set is exact."""
    which = data.draw(st.sampled_from(["both", "front_info_only"]))
    pipe = frame_pipes[which]
    stamp = next(frame_pipes["stamp"]) * S
    present = data.draw(st.sampled_from([CAMS, ("CAM_FRONT",), ("CAM_BACK",)]))
    frames, expect_err = {}, {}
    for cam in present:
        has_info = which == "both" or cam == "CAM_FRONT"
        if data.draw(st.booleans()):
            payload, words = data.draw(bad_payloads(cam))
            frames[cam] = Frame(cam, stamp, payload)
            if has_info:
                expect_err[cam] = words
        else:
            kind = data.draw(st.sampled_from(["array", "rgb8", "bgr8", "png"]))  # all lossless
            rgb = _good_rgb(cam)
            frames[cam] = Frame(
                cam,
                stamp,
                rgb
                if kind == "array"
                else rgb_to_compressed_msg(rgb, "png")
                if kind == "png"
                else rgb_to_image_msg(rgb, encoding=kind),
            )
        if not has_info:
            expect_err[cam] = ["no CameraInfo received"]
    usable = tuple(c for c in present if c not in expect_err)
    assert assembly.no_info_reason(pipe, FrameSet(stamp, frames)) == (
        "no CameraInfo CAM_BACK" if which == "front_info_only" and "CAM_BACK" in present else None
    )
    if not usable:
        exc = raises_exactly(PipelineError, pipe.process, FrameSet(stamp, frames))
        assert "0 usable camera(s), need 1" in str(exc)
        for cam, words in expect_err.items():
            assert f"{cam}: " in str(exc)
            names_one_of(str(exc), words)
        stamp += 1
        ok = pipe.process(_good_set(stamp, ("CAM_FRONT",)))  # and the pipeline goes on
        np.testing.assert_array_equal(ok.label, reference[("CAM_FRONT",)][0])
        return
    res = pipe.process(FrameSet(stamp, frames))
    assert res.cameras == usable and set(res.camera_errors) == set(expect_err)
    for cam, words in expect_err.items():
        names_one_of(res.camera_errors[cam], words)
    assert res.missing == tuple(c for c in CAMS if c not in usable)
    labels, xyz = reference[usable]
    np.testing.assert_array_equal(res.label, labels)
    np.testing.assert_array_equal(res.xyz, xyz)


@st.composite
def intrinsics(draw):
    k = np.array(_K[0], np.float64)
    kind = draw(st.sampled_from(["entry", "shape", "size"]))
    size = _SIZE
    if kind == "entry":  # any entry set to anything: only a finite K with fx, fy > 0 is kept
        k[draw(st.integers(0, 2)), draw(st.integers(0, 2))] = draw(
            st.one_of(st.sampled_from([0.0, -1.0, float("nan"), float("inf")]), st.floats())
        )
    elif kind == "shape":
        k = np.ones(draw(st.sampled_from([(2, 2), (9,), (3, 4), (0,), (3, 3, 1), (1, 3, 3)])))
    else:
        size = (draw(st.integers(-3, 400)), draw(st.integers(-3, 400)))
    return k, size


@pytest.mark.slow  # hundreds of frames through the pipeline: `make test` runs it, `make test-fast` does not
@settings(max_examples=60, **CASES)
@given(intrinsics())
def test_set_intrinsics_rejects_unusable_k(frame_pipes, reference, case) -> None:
    """set_intrinsics refuses a K that is not a finite (3, 3) with focal lengths > 0, or a size
    <= 0, with ValueError naming the camera; the old intrinsics stay and frames are exact."""
    k, size = case
    pipe = frame_pipes["both"]
    usable_k = k.shape == (3, 3) and np.all(np.isfinite(k)) and k[0, 0] > 0 and k[1, 1] > 0
    if usable_k and min(size) > 0:
        assert pipe.set_intrinsics("CAM_FRONT", k, size) is not (np.array_equal(k, _K[0]) and size == _SIZE)
    else:
        exc = raises_exactly(ValueError, pipe.set_intrinsics, "CAM_FRONT", k, size)
        assert str(exc).startswith("CAM_FRONT: ")
        names_one_of(str(exc), ["K must be a finite (3, 3) matrix", "image size"])
    pipe.set_intrinsics("CAM_FRONT", _K[0], _SIZE)
    res = pipe.process(_good_set(next(frame_pipes["stamp"]) * S, ("CAM_FRONT",)))
    np.testing.assert_array_equal(res.label, reference[("CAM_FRONT",)][0])


# -- bad input, queries: generated cases (hypothesis; helpers/strategies.py) ----------
@pytest.fixture(scope="module")
def query_pipe(model, extrinsics):
    pipe = new_pipeline(model, extrinsics, cameras=CAMS, cache_frames=3)
    with pytest.raises(PipelineError, match="no frame has been predicted yet"):
        pipe.query(Q, 0)
    for stamp in (10 * S, 11 * S, 13 * S):
        pipe.process(_good_set(stamp))
    ref = {s: pipe.query(Q, s) for s in (10 * S, 11 * S, 13 * S)}
    assert all(r.observed.any() and not r.observed.all() for r in ref.values())  # both kinds of answer
    return pipe, {s: r.labels for s, r in ref.items()}


@pytest.mark.slow  # hundreds of frames through the pipeline: `make test` runs it, `make test-fast` does not
@settings(max_examples=60, **CASES)
@given(
    st.one_of(st.just(0), st.integers(1, 30 * S), st.sampled_from([10 * S, 11 * S, 13 * S, 12 * S, 13 * S + 1])),
    st.one_of(st.none(), st.integers(0, 3 * S)),
    st.lists(st.floats(width=32, allow_nan=True, allow_infinity=True), min_size=3, max_size=60),
)
def test_pipeline_query_stamps_and_points(query_pipe, stamp, tolerance, coords) -> None:
    """A stamp with no cached frame within the tolerance: PipelineError naming it; NaN/Inf
    points: PipelineError; other points (any magnitude): a label per point, 255 and
    confidence 0 for the unseen, from the nearest cached frame; the cache is untouched."""
    pipe, ref = query_pipe
    pts = np.asarray(coords[: len(coords) // 3 * 3], np.float32).reshape(-1, 3)
    cached = pipe.cached_stamps()
    frame = cached[-1] if stamp == 0 else min(cached, key=lambda c: abs(c - stamp))
    if not np.isfinite(pts).all():
        assert (
            str(raises_exactly(PipelineError, pipe.query, pts, stamp, tolerance)) == "query points contain NaN or Inf"
        )
    elif stamp and tolerance is not None and abs(frame - stamp) > tolerance:
        exc = raises_exactly(PipelineError, pipe.query, pts, stamp, tolerance)
        assert str(exc).startswith(f"no cached frame within {tolerance / 1e9:g} s of stamp {stamp / 1e9:.9f} s")
    else:
        res = pipe.query(pts, stamp, tolerance)
        assert res.frame_stamp_ns == frame
        assert res.labels.dtype == np.uint8 and len(res.labels) == len(pts)
        np.testing.assert_array_equal(res.labels == UNOBSERVED, ~res.observed)
        assert (res.labels[res.observed] < 18).all() and (res.confidence[~res.observed] == 0).all()
        assert np.isfinite(res.confidence).all() and ((res.confidence >= 0) & (res.confidence <= 1)).all()
    assert pipe.cached_stamps() == [10 * S, 11 * S, 13 * S]
    np.testing.assert_array_equal(pipe.query(Q, 11 * S).labels, ref[11 * S])  # still answers


@pytest.mark.skipif(not fused_attention.load(), reason=f"CPU extension: {fused_attention.status()}")
def test_compiled_frustum_test_equals_torchs(monkeypatch) -> None:
    # The observed mask of every set whose cameras moved (and of every query): one compiled
    # pass where the extension is, torch's projection elsewhere; the same points either way.
    from osp_model.rig import rig_arrays

    k, t, hw = rig_arrays(384 / 1600)
    cams = Cameras.from_numpy(k, t, hw)
    gen = np.random.default_rng(7)
    pts = (gen.random((20000, 3), dtype=np.float32) - 0.5) * np.array([120, 120, 10], np.float32)
    content = tuple((hw[0] - 9 * i, hw[1] - 31 * i) for i in range(6))  # pictures padded alike and not
    got = OccupancyPipeline._hit_any(pts, cams, content)
    monkeypatch.setattr(fused_attention, "hit_pairs_supported", lambda points: False)
    want = OccupancyPipeline._hit_any(pts, cams, content)
    assert got.dtype == want.dtype == bool and 5000 < int(want.sum()) < 19000
    # The two passes round differently (< 1e-4 px): a point within 1e-3 px of the edge of a
    # camera's picture may be seen by one only; no other point may differ.
    edge = near_frustum_edge(pts, k, t, hw, content)
    assert not (got != want)[~edge].any() and int((got != want).sum()) <= 0.001 * len(pts)
    narrower = OccupancyPipeline._hit_any(pts, cams, tuple((h // 2, w // 2) for h, w in content))
    assert int(narrower.sum()) < int(want.sum())
