"""`osp export-onnx` and the exported graphs under ONNX Runtime and OpenVINO.

The shipped model is exported once per session; its graphs run on the fixture drive's frames
(six 384x216 cameras) at the camera-visible part of the node's default 0.8 m grid (~79k PoIs)
and are held against torch (fp32 backbone, the default fused decoder path).

Tolerances (issue #27): labels equal for >= 99.9 % of the PoIs and max |logit difference|
<= 1e-4. The second is asserted for >= 99.9 % of the PoIs, and 2e-3 for all: torch's own
float32 paths (fused vs hits vs float64) differ by up to ~4e-4 at a few hundred points of an
80k-point box grid, measured on this 2-core AMD EPYC (here the runtimes stayed within 1.1e-4).
"""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch
import yaml

from msg_fixtures import DRIVE_SMALL, DRIVE_SMALL_CALIBRATION
from osp_model.checkpoint import load_model
from osp_model.classes import FREE
from osp_model.geometry import Cameras, project_points
from osp_model.onnx_export import OPSET, SIDECAR, export_onnx, read_sidecar, tensorrt_problems
from osp_model.onnx_runtime import OnnxModel, check_runtime
from osp_model.pois import box_points
from osp_model.preprocess import prepare_images
from osp_model.rig import CAMERA_NAMES, rig_arrays
from osp_model.shipped import default_checkpoint
from osp_ros.calibration import YamlExtrinsics
from osp_ros.conversions import camera_info_to_intrinsics, cloud_to_points, compressed_to_rgb

from helpers.bags import BOX, VOXEL, clouds_by_stamp, fixture_frames

GRID = [-40.2, -40.2, -1.2, 39.8, 39.8, 5.2]  # the node's default pois.range (0.8 m)
LOGIT_TOL = 1e-4
LOGIT_MAX = 2e-3
SHARE = 0.999


@pytest.fixture(scope="session")
def shipped():
    model, _ = load_model(default_checkpoint())
    model.eval().set_backbone_runtime("fp32")  # the exact model: what the graphs hold
    return model


@pytest.fixture(scope="session")
def exported(shipped, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx_shipped")
    export_onnx(shipped, out)
    return out


@pytest.fixture(scope="session")
def frames(shipped):
    """Two sets of the fixture drive (its first and last anchor) as model inputs, and the
    camera-visible PoIs of the default grid."""
    images, infos = fixture_frames()
    ks = [camera_info_to_intrinsics(infos[c])[0] for c in CAMERA_NAMES]
    cam2ego = np.stack([YamlExtrinsics(DRIVE_SMALL_CALIBRATION).get(c) for c in CAMERA_NAMES])
    out = []
    for i in (0, -1):
        rgb = [compressed_to_rgb(images[c][i][1]) for c in CAMERA_NAMES]
        x, k = prepare_images(rgb, ks, shipped.cfg)
        out.append((x[None], Cameras.from_numpy(k.numpy(), cam2ego, shipped.cfg.image_size)))
    pts = torch.as_tensor(box_points(GRID, 0.8), dtype=torch.float32)
    cams = out[0][1]
    hit = project_points(pts, cams.intrinsics[0], cams.cam2ego[0], cams.image_size).hit.any(0)
    return out, pts[hit]


@pytest.fixture(scope="session")
def reference(shipped, frames):
    """torch's value maps and last-layer logits of each set: all PoIs of the first, every
    fourth of the second (the runtimes take ~9 s per 80k PoIs here)."""
    sets, pts = frames
    return [
        (x, cams, p, *torch_logits(shipped, x, cams, p)) for (x, cams), p in zip(sets, (pts, pts[::4]), strict=True)
    ]


def torch_logits(model, x, cams, pts) -> tuple[list[np.ndarray], np.ndarray]:
    with torch.inference_mode():
        mem = model.encode(x, cams)
        values = [v.reshape(v.shape[0], -1, *v.shape[-2:]).numpy() for mod in mem.values for v in mod]
        return values, model.decode(mem, pts[None])[-1][0].numpy()


def onnx_logits(om: OnnxModel, x, cams, pts) -> tuple[list[np.ndarray], np.ndarray]:
    mem = om.encode(x, cams)
    chunks = [om.decode_logits(mem, pts[s : s + 16384].numpy())[0][-1] for s in range(0, len(pts), 16384)]
    return mem.values, np.concatenate(chunks)


def test_export_writes_two_checked_graphs_and_a_sidecar_that_names_their_io(exported, shipped) -> None:
    side = json.loads((exported / SIDECAR).read_text())
    assert side["preset"] == "tiny" and side["input_size"] == [224, 384] and side["opset"] == OPSET >= 17
    assert side["cameras"] == list(CAMERA_NAMES) and len(side["class_names"]) == 18
    assert side["normalisation"]["mean"] == list(shipped.cfg.image_mean)
    for part in ("backbone", "decoder"):
        m = onnx.load(str(exported / f"{part}.onnx"))
        onnx.checker.check_model(m, full_check=True)
        assert max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) == OPSET
        ins = [(i.name, [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim]) for i in m.graph.input]
        outs = [(o.name, [d.dim_param or d.dim_value for d in o.type.tensor_type.shape.dim]) for o in m.graph.output]
        assert ins == [(i["name"], i["shape"]) for i in side[part]["inputs"]]
        assert [n for n, _ in outs] == [o["name"] for o in side[part]["outputs"]]
    # 3 attention modules (GPCA shares PCA's) x 3 levels of (N, 64, h, w)
    assert [o["shape"] for o in side["backbone"]["outputs"]] == [["N", 64, 28, 48], ["N", 64, 14, 24],
                                                                 ["N", 64, 7, 12]] * 3  # fmt: skip


def test_graphs_use_only_tensorrt_10_ops_and_no_data_dependent_shapes(exported) -> None:
    for part in ("backbone", "decoder"):
        path = exported / f"{part}.onnx"
        assert tensorrt_problems(path) == []
        ops = {n.op_type for n in onnx.load(str(path)).graph.node}
        assert not ops & {"NonZero", "Unique", "Compress", "TopK", "Loop", "If", "Scan"}
    assert "GridSample" in {n.op_type for n in onnx.load(str(exported / "decoder.onnx")).graph.node}


def test_export_command_refuses_a_missing_checkpoint_and_a_low_opset(tmp_path, capsys) -> None:
    from osp_ros.cli import main as osp_main

    assert osp_main(["export-onnx", str(tmp_path / "none.pt"), "--out", str(tmp_path / "o")]) == 2
    assert "osp export-onnx: checkpoint not found" in capsys.readouterr().err
    assert osp_main(["export-onnx", "shipped", "--out", str(tmp_path / "o"), "--opset", "16"]) == 2
    assert "opset must be >= 17" in capsys.readouterr().err
    # the any-rig model by its short name: an export for any rig (no cameras named)
    assert osp_main(["export-onnx", "shipped-anyrig", "--out", str(tmp_path / "any")]) == 0
    side = json.loads((tmp_path / "any" / "osp_onnx.json").read_text())
    assert side["cameras"] is None and side["config"]["camera_geometry"] is True


def test_op_check_names_what_tensorrt_would_refuse(tmp_path) -> None:
    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [4])
    y = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.INT64, [None, 1])
    g = onnx.helper.make_graph([onnx.helper.make_node("NonZero", ["x"], ["y"], name="nz")], "g", [x], [y])
    onnx.save(onnx.helper.make_model(g, opset_imports=[onnx.helper.make_opsetid("", 17)]), tmp_path / "bad.onnx")
    assert tensorrt_problems(tmp_path / "bad.onnx") == ["NonZero 'nz': not in TensorRT 10's ONNX operator table"]


@pytest.mark.slow
@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_runtime_equals_torch_on_the_fixture_frames(runtime, exported, frames, reference) -> None:
    assert 75_000 < len(frames[1]) < 85_000
    om = OnnxModel(exported, runtime, threads=2)
    for x, cams, pts, ref_values, ref in reference:
        values, got = onnx_logits(om, x, cams, pts)
        for a, b in zip(ref_values, values, strict=True):
            assert a.shape == b.shape
            assert np.abs(a - b).max() <= 1e-5 * max(1.0, np.abs(a).max())
        diff = np.abs(got - ref).max(-1)
        assert got.shape == ref.shape == (len(pts), 18)
        assert (diff <= LOGIT_TOL).mean() >= SHARE, f"{(diff > LOGIT_TOL).sum()} PoIs above {LOGIT_TOL}"
        assert diff.max() <= LOGIT_MAX
        assert (got.argmax(-1) == ref.argmax(-1)).mean() >= SHARE


@pytest.mark.slow
def test_predict_gates_as_torch_does_and_takes_any_number_of_points(exported, shipped, frames) -> None:
    sets, pts = frames
    x, cams = sets[0]
    sub = pts[::20]
    om = OnnxModel(exported, "onnxruntime", threads=2)
    mem = om.encode(x, cams)
    with torch.inference_mode():
        tmem = shipped.encode(x, cams)
        ref = shipped.predict(tmem, sub, confidence_threshold=0.9)
    got = om.predict(mem, sub, chunk_size=777, confidence_threshold=0.9)
    assert (got.labels == ref.labels).float().mean() >= SHARE
    assert (got.exit_layer == ref.exit_layer).float().mean() >= SHARE
    assert ref.exit_layer.min() == 0 and ref.exit_layer.max() == 2  # the gate did let points leave
    assert float((got.confidence - ref.confidence).abs().max()) <= 1e-4
    one = om.predict(mem, sub[:1], confidence_threshold=0.9)
    assert one.labels.shape == (1,) and int(one.labels[0]) == int(got.labels[0])
    # The official top-k share rule (osp eval --exit-shares) too, in one chunk: torch's predict
    # chunks the points in its own (image-cell) order, so only whole sets pick the same points.
    with torch.inference_mode():
        ref = shipped.predict(tmem, sub, chunk_size=len(sub), exit_shares=(0.001, 0.2))
    got = om.predict(mem, sub, chunk_size=len(sub), exit_shares=(0.001, 0.2))
    np.testing.assert_array_equal(np.bincount(got.exit_layer, minlength=3), np.bincount(ref.exit_layer, minlength=3))
    # A near-tie at a top-k cut swaps a pair of points between layers: a few pairs, not a share.
    swapped = int((got.exit_layer != ref.exit_layer).sum())
    assert swapped <= max(6, int(0.002 * len(sub))), swapped
    assert (got.labels == ref.labels).float().mean() >= SHARE
    with pytest.raises(ValueError, match="not both"):
        om.predict(mem, sub, confidence_threshold=0.9, exit_shares=(0.001, 0.2))
    assert om.predict(mem, sub[:0]).labels.shape == (0,)


@pytest.mark.slow
def test_degraded_set_of_five_cameras_runs_with_their_slots(exported, shipped, frames) -> None:
    sets, pts = frames
    x, cams = sets[0]
    keep = [0, 1, 2, 4, 5]  # CAM_BACK missing
    cams5 = Cameras(cams.intrinsics[:, keep], cams.cam2ego[:, keep], cams.image_size, torch.tensor(keep))
    sub = pts[::10]
    _, ref = torch_logits(shipped, x[:, keep], cams5, sub)
    _, got = onnx_logits(OnnxModel(exported, "onnxruntime", threads=2), x[:, keep], cams5, sub)
    diff = np.abs(got - ref).max(-1)
    assert (diff <= LOGIT_TOL).mean() >= SHARE and diff.max() <= LOGIT_MAX


def test_bad_inputs_get_clear_errors(exported, tmp_path, monkeypatch) -> None:
    om = OnnxModel(exported, "onnxruntime", threads=1)
    with pytest.raises(
        ValueError, match=r"exported for cameras .*CAM_FRONT.*trained for 6 cameras .*the rig has 1 \['CAM_A'\]"
    ):
        om.check_cameras(["CAM_A"])
    cams = Cameras(torch.eye(3).expand(1, 6, 3, 3), torch.eye(4).expand(1, 6, 4, 4), (448, 768))
    with pytest.raises(ValueError, match=r"images are \(448, 768\).*the export wants \(224, 384\)"):
        om.encode(torch.zeros(1, 6, 3, 448, 768), cams)
    with pytest.raises(ValueError, match="no osp_onnx.json"):
        read_sidecar(tmp_path)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for f in ("backbone.onnx", "decoder.onnx"):
        (mixed / f).symlink_to(exported / f)
    side = json.loads((exported / SIDECAR).read_text())
    side["input_size"] = side["config"]["image_size"] = [448, 768]
    (mixed / SIDECAR).write_text(json.dumps(side))
    with pytest.raises(ValueError, match=r"sidecar says input size \[448, 768\].*backbone.onnx takes \[224, 384\]"):
        OnnxModel(mixed, "onnxruntime")
    with pytest.raises(ValueError, match="model.runtime must be one of torch, onnxruntime, openvino"):
        check_runtime("tensorrt")
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "openvino" else real(n, *a))
    with pytest.raises(RuntimeError, match=r"'openvino' is not installed: pip install '\.\[onnx\]'"):
        OnnxModel(exported, "openvino")


def _cloud_labels(path) -> dict[int, dict[tuple, int]]:
    """{stamp: {(x, y, z) in mm: label}} of a replay's clouds."""
    out = {}
    for stamp, msg in clouds_by_stamp(path).items():
        arrs = cloud_to_points(msg)
        xyz = np.rint(arrs["xyz"] * 1000).astype(np.int64)
        out[stamp] = {tuple(p): int(lb) for p, lb in zip(xyz, arrs["label"], strict=True)}
    return out


@pytest.mark.slow
def test_replay_with_each_runtime_gives_the_clouds_torch_gives(exported, tmp_path) -> None:
    from osp_ros.cli import main as osp_main

    labels = {}
    for runtime in ("torch", "onnxruntime", "openvino"):
        params = tmp_path / f"{runtime}.params.yaml"
        model = {"threads": 2, "backbone_runtime": "fp32", "runtime": runtime, "onnx": str(exported)}
        p = {"model": model, "pois": {"mode": "boxes", "boxes": BOX, "voxel_size": VOXEL}, "sync": {"min_cameras": 6}}
        params.write_text(yaml.safe_dump({"occupancy_node": {"ros__parameters": p}}))
        out = tmp_path / f"out_{runtime}"
        assert osp_main(["replay", str(DRIVE_SMALL), str(out), "--params", str(params), "--no-progress"]) == 0
        labels[runtime] = _cloud_labels(out)
    for runtime in ("onnxruntime", "openvino"):
        assert sorted(labels["torch"]) == sorted(labels[runtime]) and len(labels["torch"]) == 18
        equal = total = 0
        for stamp, ref in labels["torch"].items():
            got = labels[runtime][stamp]
            union = set(ref) | set(got)  # a point in one cloud only was free (not published) in the other
            equal += sum(ref.get(p, FREE) == got.get(p, FREE) for p in union)
            total += len(union)
        assert total > 10_000 and equal / total >= SHARE, f"{runtime}: {total - equal} of {total} points differ"


@pytest.mark.slow
def test_node_assembly_loads_each_runtime_and_refuses_what_does_not_fit(exported) -> None:
    from osp_ros.assembly import ConfigError, load_model
    from osp_ros.params import DEFAULTS

    values = dict(DEFAULTS, **{"model.runtime": "onnxruntime", "model.onnx": str(exported), "model.threads": 1})
    model, line = load_model(values)
    assert line.startswith("onnxruntime (CPUExecutionProvider), preset tiny")
    assert model.cfg.image_size == (224, 384)
    model, line = load_model(dict(values, **{"model.runtime": "openvino"}))
    assert line.startswith("openvino (OpenVINO CPU f32), preset tiny")
    model, line = load_model(dict(values, **{"model.runtime": "torch", "model.backbone_runtime": "fp32"}))
    assert line.startswith("torch on cpu, model tiny from ") and line.endswith("backbone fp32")
    with pytest.raises(ConfigError, match=r"model.runtime is onnxruntime but model.onnx is ''"):
        load_model(dict(values, **{"model.onnx": ""}))
    with pytest.raises(ConfigError, match=r"exported for cameras .*the rig has 2 \['CAM_FRONT', 'CAM_BACK'\]"):
        load_model(dict(values, cameras=["CAM_FRONT", "CAM_BACK"]))


def test_diagnostics_name_the_runtime() -> None:
    from osp_ros.diagnostics import CameraStatus, DiagnosticsBuilder, NodeStatus

    cams = [CameraStatus(c, 12.0, 0.05, True) for c in CAMERA_NAMES]
    st = NodeStatus(cams, 1.0, frames_processed=1, runtime="onnxruntime (CPUExecutionProvider), preset tiny")
    summary = DiagnosticsBuilder("n").build(st).status[-1]
    assert {kv.key: kv.value for kv in summary.values}["model_runtime"] == st.runtime


def _random_offsets(model: torch.nn.Module) -> None:
    """Deformable convs that sample off the regular grid (a fresh one has zero offsets)."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for m in model.modules():
            if hasattr(m, "conv_offset"):
                m.conv_offset.weight.copy_(torch.randn(m.conv_offset.weight.shape, generator=g) * 0.02)
                m.conv_offset.bias.copy_(torch.randn(m.conv_offset.bias.shape, generator=g) * 2.0)


def test_dcn_exports_as_grid_sample_and_equals_dcn_py(tmp_path) -> None:
    """osp_model/dcn.py's DCNv2 (one GridSample for all taps, then a matmul) in ONNX Runtime."""
    import onnxruntime as ort

    from osp_model.dcn import ModulatedDeformConv2d

    torch.manual_seed(0)
    layer = ModulatedDeformConv2d(16, 24, 3, stride=2, padding=1, deform_groups=2).eval()
    _random_offsets(layer)
    x = torch.randn(2, 16, 23, 37) * 3
    with torch.no_grad():
        ref = layer(x).numpy()
        torch.onnx.export(layer, (x,), str(tmp_path / "dcn.onnx"), input_names=["x"], output_names=["y"],
                          dynamic_axes={"x": {0: "B"}}, opset_version=OPSET, dynamo=False)  # fmt: skip
    assert tensorrt_problems(tmp_path / "dcn.onnx") == []
    assert "GridSample" in {n.op_type for n in onnx.load(str(tmp_path / "dcn.onnx")).graph.node}
    sess = ort.InferenceSession(str(tmp_path / "dcn.onnx"), providers=["CPUExecutionProvider"])
    for batch in (x, x[:1]):
        got = sess.run(None, {"x": batch.numpy()})[0]
        want = ref[: len(batch)]
        assert got.shape == want.shape == (len(batch), 24, 12, 19)
        assert np.abs(got - want).max() <= 1e-5 * np.abs(want).max()


@pytest.mark.slow
def test_official_style_model_with_dcn_equals_torch(tmp_path) -> None:
    """The official recipe (caffe-style bottleneck ResNet, DCNv2 in C4 and C5, BGR input, 2-level
    FPN, the paper's decoder: E 256, 8 heads, 8 points) with random weights, the ResNet shrunk to
    50 layers at 256x448 so it runs in a test; the R101 at 1600x928 is measured in the README."""
    from osp_model.config import get_preset
    from osp_model.model import OSP

    cfg = get_preset("official_r101").replace(depth=50, image_size=(256, 448))
    torch.manual_seed(0)
    model = OSP(cfg).eval()
    _random_offsets(model)
    export_onnx(model, tmp_path)
    x = torch.randn(1, 6, 3, 256, 448) * 50
    k, t, _ = rig_arrays(448 / 1600)
    k[:, 1] *= 256 / 252  # the rig's 1600x900 scaled to 448 wide, stretched to 256 high
    cams = Cameras.from_numpy(k, t, (256, 448))
    pts = torch.as_tensor(box_points([-32, -32, -1.4, 32, 32, 3.4], 1.6), dtype=torch.float32)
    pts = pts[project_points(pts, cams.intrinsics[0], cams.cam2ego[0], (256, 448)).hit.any(0)]
    ref_values, ref = torch_logits(model, x, cams, pts)
    for runtime in ("onnxruntime", "openvino"):
        values, got = onnx_logits(OnnxModel(tmp_path, runtime, threads=2), x, cams, pts)
        assert len(values) == 3 * 2  # 3 attention modules x 2 levels
        for a, b in zip(ref_values, values, strict=True):
            assert np.abs(a - b).max() <= 1e-5 * np.abs(a).max(), runtime
        diff = np.abs(got - ref).max(-1)
        assert (diff <= LOGIT_TOL).mean() >= SHARE and diff.max() <= LOGIT_MAX, (runtime, diff.max())
        assert (got.argmax(-1) == ref.argmax(-1)).mean() >= SHARE


@pytest.mark.slow
def test_eval_with_onnxruntime_scores_as_torch_does(exported, tmp_path, capsys) -> None:
    from osp_model.data.world import generate_split
    from osp_ros.cli import main as osp_main

    generate_split(tmp_path, "val", num_scenes=1, seed=5, scale=0.24, frames_per_scene=4, keyframes_only=True)
    res = {}
    for runtime in ("torch", "onnxruntime"):
        js = tmp_path / f"{runtime}.json"
        args = ["eval", "--data", str(tmp_path), "--region", "20", "--json", str(js), "--runtime", runtime]
        assert osp_main([*args, "--onnx", str(exported)] if runtime != "torch" else args) == 0
        res[runtime] = json.loads(js.read_text())
    capsys.readouterr()
    torch_res, ort = res["torch"], res["onnxruntime"]
    assert ort["runtime"] == "onnxruntime" and torch_res["backbone_runtime"] == "fp32"
    assert ort["frames"] == torch_res["frames"] >= 1 and ort["model"]["voxels"] == torch_res["model"]["voxels"] > 1000
    assert abs(ort["model"]["mIoU"] - torch_res["model"]["mIoU"]) <= 0.5
    assert abs(ort["model"]["geometric_IoU"] - torch_res["model"]["geometric_IoU"]) <= 0.5
    assert osp_main(["eval", "--data", str(tmp_path), "--runtime", "openvino"]) == 2
    assert "--runtime openvino needs --onnx DIR" in capsys.readouterr().err
