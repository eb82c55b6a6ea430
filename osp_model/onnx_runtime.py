"""The exported model (`onnx_export`) run by ONNX Runtime or OpenVINO, behind `OSP`'s calls.

`OnnxModel` answers what the node's pipeline, `osp replay` and `osp eval` ask of an `OSP`:
`cfg`, `encode(images, cameras)` (the backbone graph, once per set) and `predict(memory,
points, ...)` (the decoder graph on chunks of points, with the same confidence gating: every
layer's logits come out of the graph, and a point leaves at the first layer whose max
softmax reaches the threshold, as `OSP.predict` lets it). Runtimes are imported only when a
model is made, and a runtime that is not installed fails with the command that installs it.

ONNX Runtime takes the TensorRT execution provider where it exists, else CUDA's, else the
CPU's; OpenVINO runs on its CPU device in float32 (its default on CPUs with bfloat16 is
bfloat16, which would not hold the equality the tests assert).
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .camera_geometry import camera_geometry_features
from .config import OSPConfig
from .geometry import Cameras
from .model import Cancelled, Prediction, _check_gate, exit_counts
from .onnx_export import read_sidecar
from .rig import model_cameras, rig_mismatch

RUNTIMES = ("torch", "onnxruntime", "openvino")
INSTALL_HINT = "pip install '.[onnx]' in the osp checkout (or `make onnx`)"
ORT_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")

__all__ = ["INSTALL_HINT", "OnnxMemory", "OnnxModel", "RUNTIMES", "check_runtime", "load"]


def check_runtime(runtime: str) -> None:
    """ValueError for an unknown runtime name, RuntimeError (with the install command) for one
    that is not installed."""
    if runtime not in RUNTIMES:
        raise ValueError(f"model.runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
    if runtime != "torch" and importlib.util.find_spec(runtime) is None:
        raise RuntimeError(f"runtime {runtime!r} is not installed: {INSTALL_HINT}")


@dataclass
class OnnxMemory:
    """One set's value maps (the backbone graph's outputs) and its cameras (`DecoderMemory`'s role)."""

    values: list[np.ndarray]
    cameras: Cameras
    level_shapes: list[tuple[int, int]]


class _Session:
    """One graph in one runtime: run(dict of numpy inputs) -> list of numpy outputs."""

    def __init__(self, path: Path, runtime: str, threads: int, providers: Sequence[str] | None):
        self.runtime = runtime
        if runtime == "onnxruntime":
            import onnxruntime as ort

            opts = ort.SessionOptions()
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
            available = ort.get_available_providers()
            wanted = list(providers) if providers else [p for p in ORT_PROVIDERS if p in available]
            self.sess = ort.InferenceSession(str(path), opts, providers=wanted)
            self.device = self.sess.get_providers()[0]
            self.outputs = [o.name for o in self.sess.get_outputs()]
            self.inputs = {i.name for i in self.sess.get_inputs()}
        else:
            import openvino as ov

            core = ov.Core()
            config = {"INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": "f32"}
            self.sess = core.compile_model(str(path), "CPU", config)
            self.device = "OpenVINO CPU f32"
            self.request = self.sess.create_infer_request()
            self.outputs = [o.get_any_name() for o in self.sess.outputs]
            self.inputs = {i.get_any_name() for i in self.sess.inputs}

    def input_shape(self, index: int = 0) -> list:
        """The graph's declared shape of input `index` (a dynamic axis: a name or None)."""
        if self.runtime == "onnxruntime":
            return list(self.sess.get_inputs()[index].shape)
        dims = self.sess.inputs[index].get_partial_shape()
        return [d.get_length() if d.is_static else None for d in dims]

    def run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        # The exporter drops an input the graph does not use (camera_slots of a model without
        # slot embeddings): feed only what this graph takes.
        feeds = {k: v for k, v in feeds.items() if k in self.inputs}
        if self.runtime == "onnxruntime":
            return self.sess.run(None, feeds)
        res = self.request.infer(feeds)
        return [np.asarray(res[o]) for o in self.sess.outputs]


class OnnxModel:
    """An `osp export-onnx` directory run by `runtime` ("onnxruntime" or "openvino")."""

    def __init__(
        self,
        export_dir: str | os.PathLike,
        runtime: str = "onnxruntime",
        threads: int = 2,
        providers: Sequence[str] | None = None,
    ):
        if runtime not in ("onnxruntime", "openvino"):
            raise ValueError(f"OnnxModel runs onnxruntime or openvino, got {runtime!r}")
        check_runtime(runtime)
        self.dir = Path(export_dir)
        self.sidecar = read_sidecar(self.dir)
        self.cfg = OSPConfig.from_dict(self.sidecar["config"])
        self.trained_cameras = model_cameras(self.cfg, self.sidecar)  # the sidecar names them as meta does
        self.runtime = runtime
        self.backbone = _Session(self.dir / self.sidecar["backbone"]["file"], runtime, threads, providers)
        self.decoder = _Session(self.dir / self.sidecar["decoder"]["file"], runtime, threads, providers)
        self.value_names = [o["name"] for o in self.sidecar["backbone"]["outputs"]]
        size = list(self.sidecar["input_size"])
        graph = self.backbone.input_shape(0)[-2:]
        if graph != size or list(self.cfg.image_size) != size:
            raise ValueError(
                f"{self.dir}: the sidecar says input size {size} (config {list(self.cfg.image_size)}), "
                f"backbone.onnx takes {graph}: not one export"
            )
        self.device = torch.device("cpu")  # where inputs and results live (torch tensors on the CPU)

    @property
    def provider(self) -> str:
        """What runs the graphs: the ONNX Runtime execution provider, or OpenVINO's device."""
        return self.backbone.device

    def describe(self) -> str:
        """One line for logs and diagnostics: runtime, provider, preset, export directory."""
        return f"{self.runtime} ({self.provider}), preset {self.cfg.name}, {self.dir}"

    def eval(self) -> OnnxModel:
        return self

    def to(self, device: torch.device | str) -> OnnxModel:
        """Itself: the runtime chose its device; only the CPU holds its inputs and results."""
        if torch.device(device).type != "cpu":
            raise ValueError(f"an exported model takes its inputs on the CPU, not {device}")
        return self

    def check_cameras(self, names: Sequence[str]) -> None:
        """ValueError unless the export runs on cameras `names` (the sidecar's `cameras`, in
        that order, for a model with camera embeddings; any 1 to 12 without)."""
        mismatch = rig_mismatch(self.trained_cameras, names)
        if mismatch:
            raise ValueError(f"{self.dir}: exported for cameras {self.sidecar.get('cameras')}: {mismatch}")

    def encode(self, images: torch.Tensor, cameras: Cameras) -> OnnxMemory:
        """The backbone graph on one set: images (1, N, 3, H, W) normalised, as `OSP.encode`."""
        if images.dim() != 5 or images.shape[0] != 1:
            raise ValueError(f"images must be (1, N, 3, H, W), got {tuple(images.shape)}")
        size = tuple(self.sidecar["input_size"])
        if tuple(images.shape[-2:]) != size or tuple(cameras.image_size) != size:
            raise ValueError(
                f"images are {tuple(images.shape[-2:])} (cameras for {cameras.image_size}), the export wants {size}"
            )
        slots = cameras.slot_index().cpu().numpy().astype(np.int64)
        if self.cfg.camera_embeds and (slots.min() < 0 or slots.max() >= self.cfg.num_cams):
            raise ValueError(f"camera slots {slots.tolist()}: the export has {self.cfg.num_cams} cameras")
        x = images[0].detach().cpu().numpy().astype(np.float32, copy=False)
        feeds = {"images": np.ascontiguousarray(x), "camera_slots": slots}
        if self.cfg.camera_geometry:  # each camera's mounting and field of view: a model for any rig
            feeds["camera_geometry"] = camera_geometry_features(cameras).cpu().numpy().astype(np.float32)
        values = self.backbone.run(feeds)
        shapes = [tuple(s) for s in self.sidecar["level_shapes"]]
        return OnnxMemory(values, cameras, shapes)

    def plan_points(self, points: Any, cameras: Cameras, frame: int = 0, chunk_size: int = 16384) -> torch.Tensor:
        """The points themselves: the graph computes everything per call (no plan to keep)."""
        return torch.as_tensor(np.asarray(points), dtype=torch.float32).reshape(-1, 3)

    def decode_logits(self, memory: OnnxMemory, points: np.ndarray) -> list[np.ndarray]:
        """The decoder graph on (P, 3) points: [(L, P, C) logits, (P,) labels, (P,) confidence]."""
        k = memory.cameras.intrinsics[0].cpu().numpy().astype(np.float32)
        t = memory.cameras.cam2ego[0].cpu().numpy().astype(np.float32)
        feeds = {"points": np.ascontiguousarray(points, np.float32), "intrinsics": k, "cam2ego": t}
        feeds.update(zip(self.value_names, memory.values, strict=True))
        return self.decoder.run(feeds)

    def predict(
        self,
        memory: OnnxMemory,
        points: Any,
        frame: int = 0,
        chunk_size: int = 16384,
        confidence_threshold: float | None = None,
        return_probs: bool = False,
        cancel: Callable[[], bool] | None = None,
        exit_shares: Sequence[float] | None = None,
    ) -> Prediction:
        """Labels and confidence of any number of points, as `OSP.predict` (frame 0 only), with
        either gate (`confidence_threshold` or `exit_shares`, per chunk). Chunks are taken in
        the caller's order, while torch's predict chunks in its image-cell order, so with more
        points than `chunk_size` the share rule picks other points than torch's does (the same
        counts). The graph computes every layer for every point, so the work fraction is 1."""
        if frame != 0:
            raise ValueError("an exported model runs one set at a time (frame 0)")
        _check_gate(confidence_threshold, exit_shares, chunk_size, self.cfg.num_layers)
        pts = torch.as_tensor(np.asarray(points), dtype=torch.float32).reshape(-1, 3).numpy()
        n, layers = len(pts), self.cfg.num_layers
        labels, conf = np.empty(n, np.int64), np.empty(n, np.float32)
        exit_layer = np.full(n, layers - 1, np.int64)
        probs = np.empty((n, self.cfg.num_classes), np.float32) if return_probs else None
        for start in range(0, n, max(1, int(chunk_size))):
            if cancel is not None and cancel():
                raise Cancelled(f"cancelled after {start} of {n} points")
            sl = slice(start, min(n, start + chunk_size))
            logits, lb, cf = self.decode_logits(memory, pts[sl])
            if confidence_threshold is None and exit_shares is None and not return_probs:
                labels[sl], conf[sl] = lb, cf
                continue
            p = _softmax(logits)  # (L, Q, C)
            layer = np.full(p.shape[1], layers - 1, np.int64)
            if confidence_threshold is not None:
                passed = p[:-1].max(-1) >= confidence_threshold  # (L-1, Q)
                early = passed.any(0)
                layer[early] = passed.argmax(0)[early]
            elif exit_shares is not None:
                layer = _exit_layers(p, exit_shares)
            chosen = p[layer, np.arange(p.shape[1])]
            labels[sl], conf[sl], exit_layer[sl] = chosen.argmax(-1), chosen.max(-1), layer
            if probs is not None:
                probs[sl] = chosen
        out_probs = None if probs is None else torch.from_numpy(probs)
        return Prediction(torch.from_numpy(labels), torch.from_numpy(conf), torch.from_numpy(exit_layer), 1.0,
                          out_probs)  # fmt: skip


def _exit_layers(p: np.ndarray, shares: Sequence[float]) -> np.ndarray:
    """(Q,) the layer each point of a chunk leaves at under `exit_shares`: after layer i, the
    `exit_counts` most confident of the points still running (as OSP.predict)."""
    layers, q = p.shape[0], p.shape[1]
    layer = np.full(q, layers - 1, np.int64)
    running = np.ones(q, bool)
    for i, k in enumerate(exit_counts(q, shares, layers)):
        idx = np.flatnonzero(running)
        top = idx[np.argsort(-p[i, idx].max(-1), kind="stable")[:k]]
        layer[top], running[top] = i, False
    return layer


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def load(export_dir: str | os.PathLike, runtime: str, threads: int = 2) -> OnnxModel:
    """An `OnnxModel` of an export directory (ValueError: not one; RuntimeError: runtime missing)."""
    return OnnxModel(export_dir, runtime, threads)
