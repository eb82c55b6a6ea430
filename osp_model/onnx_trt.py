"""TensorRT engines of an export (scripts/build_trt_engine.sh) checked against ONNX Runtime.

    python -m osp_model.onnx_trt EXPORT_DIR --precision fp32|fp16

runs both engines on six random images of the nuScenes rig and camera-visible PoIs, runs the
same inputs through ONNX Runtime on the CPU, and prints the differences (backbone value maps,
decoder logits, label agreement); exit status 1 when they exceed the bounds below. Needs the
`tensorrt` Python package and a CUDA build of torch (its tensors are the engines' buffers).
NOT RUN YET: written without a GPU (issue 27); scripts/device_check.sh runs it where one is lent.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

# Bounds per precision: max |logit difference| and the share of PoIs whose labels agree.
BOUNDS = {"fp32": (1e-3, 0.999), "fp16": (5e-2, 0.99)}


class TrtEngine:
    """One serialized engine: run(dict of numpy inputs) -> {output name: numpy array}."""

    def __init__(self, path: Path):
        import tensorrt as trt

        self.trt = trt
        runtime = trt.Runtime(trt.Logger(trt.Logger.WARNING))
        self.engine = runtime.deserialize_cuda_engine(path.read_bytes())
        if self.engine is None:
            raise RuntimeError(f"{path}: TensorRT could not load the engine")
        self.context = self.engine.create_execution_context()
        names = [self.engine.get_tensor_name(i) for i in range(self.engine.num_io_tensors)]
        mode = self.engine.get_tensor_mode
        self.inputs = [n for n in names if mode(n) == trt.TensorIOMode.INPUT]
        self.outputs = [n for n in names if mode(n) == trt.TensorIOMode.OUTPUT]

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        keep = {}
        for name in self.inputs:
            t = torch.from_numpy(np.ascontiguousarray(feeds[name])).cuda()
            keep[name] = t
            self.context.set_input_shape(name, tuple(t.shape))
            self.context.set_tensor_address(name, t.data_ptr())
        out = {}
        for name in self.outputs:
            shape = tuple(self.context.get_tensor_shape(name))
            dtype = torch.from_numpy(np.zeros(0, self.trt.nptype(self.engine.get_tensor_dtype(name)))).dtype
            out[name] = torch.empty(shape, dtype=dtype, device="cuda")
            self.context.set_tensor_address(name, out[name].data_ptr())
        stream = torch.cuda.current_stream()
        if not self.context.execute_async_v3(stream.cuda_stream):
            raise RuntimeError("TensorRT execution failed")
        stream.synchronize()
        return {k: v.cpu().numpy() for k, v in out.items()}


def compare(export_dir: Path, precision: str, points: int = 16384) -> int:
    """Engines vs ONNX Runtime (CPU) on the same inputs; prints the figures, returns 0 / 1."""
    from .bench import _visible_points, rig_cameras
    from .onnx_runtime import OnnxModel

    om = OnnxModel(export_dir, "onnxruntime", providers=["CPUExecutionProvider"])
    cfg = om.cfg
    torch.manual_seed(0)
    images = torch.randn(1, 6, 3, *cfg.image_size)
    cams = rig_cameras(cfg, torch.device("cpu"))
    pts = _visible_points(cfg, points).numpy()
    mem = om.encode(images, cams)
    ref_logits, ref_labels, _ = om.decode_logits(mem, pts)
    bb = TrtEngine(export_dir / f"backbone.{precision}.engine")
    dec = TrtEngine(export_dir / f"decoder.{precision}.engine")
    slots = cams.slot_index().numpy().astype(np.int64)
    values = bb.run({"images": images[0].numpy(), "camera_slots": slots})
    vdiff = max(float(np.abs(values[n] - v).max()) for n, v in zip(om.value_names, mem.values, strict=True))
    feeds = {"points": pts, "intrinsics": cams.intrinsics[0].numpy(), "cam2ego": cams.cam2ego[0].numpy()}
    feeds.update(zip(om.value_names, mem.values, strict=True))  # ORT's value maps: the decoder alone
    got = dec.run(feeds)
    ldiff = float(np.abs(got["logits"][-1] - ref_logits[-1]).max())
    agree = float((got["labels"] == ref_labels).mean())
    print(f"TensorRT {precision} vs ONNX Runtime CPU, {cfg.name}, {len(pts)} PoIs:")
    print(f"  backbone max |value diff| {vdiff:.2e}; decoder max |logit diff| {ldiff:.2e}; labels equal {agree:.4%}")
    tol, share = BOUNDS[precision]
    ok = ldiff <= tol and agree >= share
    print(f"  {'ok' if ok else 'FAILED'}: bounds max |logit diff| <= {tol:g}, labels >= {share:.1%}")
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m osp_model.onnx_trt", description=__doc__.splitlines()[0])
    p.add_argument("export_dir", type=Path)
    p.add_argument("--precision", choices=sorted(BOUNDS), default="fp32")
    p.add_argument("--points", type=int, default=16384)
    args = p.parse_args(argv)
    return compare(args.export_dir, args.precision, args.points)


if __name__ == "__main__":
    sys.exit(main())
