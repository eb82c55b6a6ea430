"""The fused hit-pair attention: the compiled CPU extension, its build and its autograd op.

`osp_model/csrc/hits_attn.cpp` does, in one pass per (point, camera) pair, what the hit
path does with a gathered grid, grid_sample and a weighted sum: sampling locations from the
pair's image location plus the raw offsets of its point, the four bilinear taps of every
sampling point, weighted and accumulated straight into the pair's output row.

The same library holds the rest of the decoder's inference on CPU, where the profile put
time: `csrc/decoder_block.cpp` (a layer's work after its attention, the attention's rows, the
group points and the point head, in row tiles), `csrc/position_encoder.cpp` (the position
encoder, points to embeddings in one pass) and `csrc/hit_pairs.cpp` (the (point, camera) hit
pairs and the order of the points that lets the kernel read its rows in sequence).

It is compiled ahead of time by `make setup` (`python -m osp_model.fused_attention build`)
into the virtual environment, under a folder named by a hash of the source, the torch
version, the flags and this CPU's instruction sets (it is built with -march=native).
Importing osp never compiles: `load()` only looks for that built library, so a missing
compiler, a failed build, a changed source or another CPU leaves the extension absent and
the callers on the hit path (`deformable_attention.attention_path`).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import torch

from .geometry import DEPTH_EPS, Cameras, ego_to_camera
from .inference_weights import padded_columns, stacked_transposed, transposed

NAME = "osp_hits_attn"
_CSRC = Path(__file__).with_name("csrc")
SOURCES = [_CSRC / name for name in ("hits_attn.cpp", "decoder_block.cpp", "position_encoder.cpp", "hit_pairs.cpp")]
HEADERS = [_CSRC / "tile_gemm.h", _CSRC / "approx_math.h"]
# -fno-trapping-math lets gcc vectorise the tap arithmetic (float compares and conversions).
CFLAGS = ["-O3", "-march=native", "-mprefer-vector-width=512", "-fno-trapping-math", "-fopenmp", "-DNDEBUG"]

_lock = threading.Lock()
_state: dict[str, object] = {}


def _cpu_flags() -> str:
    """This CPU's instruction-set flags (a -march=native binary runs only where they match)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return " ".join(sorted(line.split(":", 1)[1].split()))
    except OSError:
        pass
    import platform

    return platform.machine()


def build_tag() -> str:
    """Hash of what the binary depends on: source, torch version, flags, the CPU's features."""
    h = hashlib.sha256()
    for src in SOURCES + HEADERS:
        h.update(src.read_bytes())
    h.update(torch.__version__.encode())
    h.update(" ".join(CFLAGS).encode())
    h.update(_cpu_flags().encode())
    return h.hexdigest()[:16]


def build_dir() -> Path:
    """Where the built library lives: OSP_EXT_DIR, else inside the running environment."""
    root = os.environ.get("OSP_EXT_DIR") or os.path.join(sys.prefix, "lib", "osp_ext")
    return Path(root) / f"{NAME}-{build_tag()}"


def library_path() -> Path:
    return build_dir() / f"{NAME}.so"


def load() -> bool:
    """Load the built CPU extension if it is there (never builds); True when its ops exist."""
    with _lock:
        if "ok" in _state:
            return bool(_state["ok"])
        path = library_path()
        if os.environ.get("OSP_NO_EXTENSION"):
            _state.update(ok=False, reason="OSP_NO_EXTENSION is set")
        elif not path.exists():
            _state.update(ok=False, reason=f"not built ({path} missing; run `make setup`)")
        else:
            try:
                torch.ops.load_library(str(path))
                _state.update(ok=True, reason=f"loaded {path}")
            except (OSError, RuntimeError) as exc:
                _state.update(ok=False, reason=f"failed to load {path}: {exc}")
        return bool(_state["ok"])


def status() -> str:
    """One line: whether the extension is loaded, and why not."""
    load()
    return str(_state["reason"])


def _loaded() -> bool:
    """`load()` without its lock once the extension is in."""
    return bool(_state.get("ok")) or load()


def _require() -> None:
    """Raise, saying why, unless the CPU extension is loaded."""
    if not _loaded():
        raise RuntimeError(f"the fused attention extension is not available: {status()}")


def _level_lists(level_shapes: Sequence[Sequence[int]]) -> tuple[list[int], list[int]]:
    """The ops' int[] heights and widths of the levels."""
    return [int(h) for h, _ in level_shapes], [int(w) for _, w in level_shapes]


def _has_kernel(x: torch.Tensor, widths: tuple[int, int] | int, known: frozenset) -> bool:
    """True where a tiled kernel runs: a float32 CPU tensor, widths it has, the extension loaded."""
    return x.dtype == torch.float32 and x.device.type == "cpu" and widths in known and _loaded()


def build(verbose: bool = False) -> Path:
    """Compile the extension into `build_dir()` (about a minute with gcc) and return its path."""
    from torch.utils import cpp_extension

    out = build_dir()
    out.mkdir(parents=True, exist_ok=True)
    cpp_extension.load(
        name=NAME,
        sources=[str(s) for s in SOURCES],
        extra_cflags=CFLAGS,
        extra_ldflags=["-fopenmp"],
        build_directory=str(out),
        is_python_module=False,
        verbose=verbose,
    )
    _drop_stale_builds()
    return library_path()


def _drop_stale_builds() -> None:
    """Remove the builds of other sources (named by their hash) beside this one in the
    environment: none of them can load. A shared OSP_EXT_DIR may hold other checkouts' builds."""
    if os.environ.get("OSP_EXT_DIR"):
        return
    out = build_dir()
    for old in out.parent.glob(f"{NAME}-*"):
        if old != out and old.is_dir():
            shutil.rmtree(old, ignore_errors=True)


class _HitsAttention(torch.autograd.Function):
    @staticmethod
    def forward(ctx, value, heights, widths, cam, point, uv, offsets, weights, logits):
        out = torch.ops.osp.hits_attn_forward(value, heights, widths, cam, point, uv, offsets, weights, logits)
        ctx.save_for_backward(value, cam, point, uv, offsets, weights)
        ctx.shapes = (heights, widths)
        ctx.logits = logits
        return out

    @staticmethod
    def backward(ctx, grad_out):
        value, cam, point, uv, offsets, weights = ctx.saved_tensors
        heights, widths = ctx.shapes
        need_value = ctx.needs_input_grad[0]
        g_value, g_off, g_weight, g_uv = torch.ops.osp.hits_attn_backward(
            grad_out, value, heights, widths, cam, point, uv, offsets, weights, ctx.logits, need_value
        )
        # Pairs of one reference point (its hits in several cameras) add up in its row.
        g_offsets = g_weights = None
        if ctx.needs_input_grad[6]:
            g_offsets = offsets.new_zeros(offsets.shape).index_add_(0, point, g_off)
        if ctx.needs_input_grad[7]:
            g_weights = weights.new_zeros(weights.shape).index_add_(0, point, g_weight)
        return (
            g_value if need_value else None,
            None,
            None,
            None,
            None,
            g_uv if ctx.needs_input_grad[5] else None,
            g_offsets,
            g_weights,
            None,
        )


def hits_attention(
    value: torch.Tensor,
    level_shapes: Sequence[Sequence[int]],
    pair_camera: torch.Tensor,
    pair_point: torch.Tensor,
    pair_uv: torch.Tensor,
    offsets: torch.Tensor,
    weights: torch.Tensor,
    logits: bool = False,
) -> torch.Tensor:
    """Fused deformable attention of (point, camera) pairs: the CPU extension (`load()` must be
    True), or for CUDA tensors the Triton kernels of `fused_attention_cuda`.

    value (C, S, H, D) from `pack_values`; level_shapes per level (h, w); pair_camera (K,)
    sorted ascending; pair_point (K,) the row of each pair in offsets / weights; pair_uv (K, 2)
    normalised image location; offsets (R, H*L*P*2) raw sampling offsets in level pixels
    (x, y innermost); weights (R, H*L*P) attention weights, or with `logits` the logits
    whose softmax over (level, point) are the weights (computed in the kernel). Rows may be
    strided views (the columns of one matmul). Returns (K, H*D), equal to `ms_deform_attn`
    for each pair.
    """
    if value.is_cuda:
        from .fused_attention_cuda import hits_attention_cuda

        return hits_attention_cuda(value, level_shapes, pair_camera, pair_point, pair_uv, offsets, weights, logits)
    _require()
    heights, widths = _level_lists(level_shapes)
    return _HitsAttention.apply(
        value,
        heights,
        widths,
        pair_camera.contiguous(),
        pair_point.contiguous(),
        pair_uv.contiguous(),
        offsets,
        weights,
        bool(logits),
    )


def hits_attention_mean(
    value: torch.Tensor,
    level_shapes: Sequence[Sequence[int]],
    pair_camera: torch.Tensor,
    pair_point: torch.Tensor,
    pair_uv: torch.Tensor,
    offsets: torch.Tensor,
    weights: torch.Tensor,
    logits: bool,
    group: int,
    rows: int,
    offset_bias: torch.Tensor | None = None,
    weight_bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """`hits_attention` averaged over the pairs of each row `pair_point // group`, in one call
    (no autograd: inference on the CPU extension). Returns (rows, H*D), zero where a row has
    no pairs; equal to index_add_ of the pairs' rows divided by their count. offset_bias
    (H*L*P*2,) and weight_bias (H*L*P,), when given, are added to every row of offsets and
    weights (their linear layer's bias, left out of its matmul)."""
    _require()
    return torch.ops.osp.hits_attn_mean(
        value,
        *_level_lists(level_shapes),
        pair_camera.contiguous(),
        pair_point.contiguous(),
        pair_uv.contiguous(),
        offsets,
        weights,
        bool(logits),
        int(group),
        int(rows),
        None if offset_bias is None else offset_bias.contiguous(),
        None if weight_bias is None else weight_bias.contiguous(),
    )


# (embed_dim, ffn_dim) pairs `decoder_block` has a kernel for: the tiny preset's, the tests'.
BLOCK_WIDTHS = frozenset({(64, 128), (32, 64)})


def decoder_block_supported(embed_dim: int, ffn_dim: int, tensor: torch.Tensor) -> bool:
    """True where `decoder_block` runs: a float32 CPU tensor, widths it has, the extension loaded."""
    return _has_kernel(tensor, (embed_dim, ffn_dim), BLOCK_WIDTHS)


def decoder_block(
    mean: torch.Tensor,
    query: torch.Tensor,
    output_proj: torch.nn.Linear,
    norm1: torch.nn.LayerNorm,
    ffn1: torch.nn.Linear,
    ffn2: torch.nn.Linear,
    norm2: torch.nn.LayerNorm,
    group: tuple[torch.Tensor, torch.nn.Linear] | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """A decoder layer after its attention, in one call (inference, float32 CPU):
    out = norm2(x + ffn2(relu(ffn1(x)))) with x = norm1(output_proj(mean) + query). `query`
    may be one row expanded to all (stride 0): the first layer's zeros, never written out.

    Returns (out, group points): with `group` = (points (Q, 3), offsets layer), each output
    row's group points, points + offsets(out) viewed (Q, M, 3), flat (Q * M, 3), computed
    while the row is in the cache; None without `group` or where M > 5."""
    _require()
    extra: tuple = ()
    if group is not None and group[1].out_features <= 15:
        points, offsets = group
        extra = (points, *padded_columns(offsets.weight, offsets.bias, 16), offsets.out_features // 3)
    out, points_out = torch.ops.osp.decoder_block(
        mean,
        query,
        transposed(output_proj.weight),
        output_proj.bias,
        norm1.weight,
        norm1.bias,
        float(norm1.eps),
        transposed(ffn1.weight),
        ffn1.bias,
        transposed(ffn2.weight),
        ffn2.bias,
        norm2.weight,
        norm2.bias,
        float(norm2.eps),
        *extra,
    )
    return out, points_out if extra else None


# (hidden, out) widths `position_encoding` has a kernel for: the tiny preset's MLP, the tests'.
MLP_WIDTHS = frozenset({(64, 64), (32, 32)})


def position_encoding(
    points: torch.Tensor,
    lo: torch.Tensor,
    size: torch.Tensor,
    dim_t: torch.Tensor,
    first: torch.nn.Linear,
    second: torch.nn.Linear,
) -> torch.Tensor | None:
    """second(relu(first(sine features of (points - lo) / size))) for points (Q, 3) in one call
    (inference, float32 CPU): what `PositionEncoder` computes. None where there is no kernel
    for these widths (the caller runs torch's ops)."""
    if not _has_kernel(points, (first.out_features, second.out_features), MLP_WIDTHS):
        return None
    return torch.ops.osp.position_encoding(
        points, lo, size, dim_t, transposed(first.weight), first.bias, transposed(second.weight), second.bias
    )


# Embedding widths `point_head` and `sum_linear` have kernels for (the head: up to HEAD_MAX_CLASSES classes).
EMBED_WIDTHS = frozenset({64, 32})
HEAD_MAX_CLASSES = 32


def point_head(x: torch.Tensor, mlp: torch.nn.Sequential, softmax: bool = False) -> torch.Tensor | None:
    """The point head's Linear-LN-ReLU-Linear-LN-ReLU-Linear in one call (inference, float32
    CPU), with `softmax` the softmax of its logits; None where there is no kernel for its
    widths (the caller runs torch's ops)."""
    first, norm1, _, second, norm2, _, last = mlp
    if last.out_features > HEAD_MAX_CLASSES or not _has_kernel(x, first.in_features, EMBED_WIDTHS):
        return None
    w3t, b3 = padded_columns(last.weight, last.bias, HEAD_MAX_CLASSES)
    return torch.ops.osp.point_head(
        x,
        transposed(first.weight),
        first.bias,
        norm1.weight,
        norm1.bias,
        float(norm1.eps),
        transposed(second.weight),
        second.bias,
        norm2.weight,
        norm2.bias,
        float(norm2.eps),
        w3t,
        b3,
        last.out_features,
        bool(softmax),
    )


def class_max(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`x.max(-1)` of a (Q, C) float32 CPU tensor, in one pass where the extension is loaded
    (the same values and first indices, a NaN counting as the largest); torch's elsewhere."""
    grad = torch.is_grad_enabled() and x.requires_grad
    if grad or x.dim() != 2 or x.shape[1] == 0 or x.dtype != torch.float32 or x.device.type != "cpu" or not _loaded():
        values, indices = x.max(-1)
        return values, indices
    return torch.ops.osp.class_max(x)


def sum_linear(
    x: torch.Tensor, y: torch.Tensor | None, weight: torch.Tensor | Sequence[torch.Tensor]
) -> torch.Tensor | None:
    """(x + y) @ weight^T in one call without the sum written out (inference, float32 CPU),
    x @ weight^T for y None, or None where there is no kernel (widths 64 or 32 in, a multiple
    of 16 out). A sequence of weights is their concatenation along the outputs."""
    weights = [weight] if isinstance(weight, torch.Tensor) else list(weight)
    n = sum(w.shape[0] for w in weights)
    if n % 16 or weights[0].dtype != torch.float32 or not _has_kernel(x, x.shape[-1], EMBED_WIDTHS):
        return None
    wt = transposed(weights[0]) if len(weights) == 1 else stacked_transposed(weights)
    return torch.ops.osp.sum_linear(x, y, wt)


def sine_encoding(normalized: torch.Tensor, dim_t: torch.Tensor) -> torch.Tensor:
    """`position_encoding.sine_encoding` in one pass (no autograd): (..., 3) -> (..., 3F)."""
    _require()
    flat = normalized.reshape(-1, 3).contiguous()
    out = torch.ops.osp.sine_encoding(flat, dim_t.to(normalized.dtype).contiguous())
    return out.view(*normalized.shape[:-1], out.shape[-1])


def hit_pairs_supported(points: torch.Tensor) -> bool:
    """True where `hit_pairs` runs: float32 CPU points without autograd, the extension loaded."""
    grad = torch.is_grad_enabled() and points.requires_grad
    return points.dtype == torch.float32 and points.device.type == "cpu" and not grad and _loaded()


# The camera ops: the points' projection into every camera of their frame, as
# `geometry.project_points` computes it, in one pass (inference, float32 CPU).


# The last cameras' arguments, with copies of the tensors they came from: a predict asks for
# them about ten times (its hit pairs, those of each layer's group points), and inverting the
# extrinsics with torch's small ops took 0.13 ms each time.
_last_camera_args: tuple | None = None


def _camera_args(cameras: Cameras, eps: float) -> tuple:
    """The ops' camera arguments: ego-to-camera rotations and translations, intrinsics, image
    height and width, the depth epsilon."""
    global _last_camera_args
    k, t = cameras.intrinsics, cameras.cam2ego
    last = _last_camera_args  # one read: another thread may replace it
    if last is not None and last[0] == (cameras.image_size, eps, k.device, t.device, k.dtype, t.dtype):
        if torch.equal(last[1], k) and torch.equal(last[2], t):  # the same numbers, however made
            return last[3]
    k, t = k.clone(), t.clone()  # kept: a caller's later change to its tensors must not reach them
    e2c = ego_to_camera(t)
    h, w = cameras.image_size
    args = (e2c[..., :3, :3], e2c[..., :3, 3], k, int(h), int(w), float(eps))
    _last_camera_args = ((cameras.image_size, eps, k.device, t.device, k.dtype, t.dtype), k, t, args)
    return args


def hit_pairs(
    points: torch.Tensor, frame: torch.Tensor, cameras: Cameras, eps: float = DEPTH_EPS
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(point, flat camera, normalised uv) of every (point, camera) hit of points (Q, 3) in the
    cameras of their frames (Q,): what `decoder.make_hit_pairs` builds, in its order."""
    _require()
    return torch.ops.osp.hit_pairs(points, frame, *_camera_args(cameras, eps))


def locality_order(
    points: torch.Tensor, frame: torch.Tensor, cameras: Cameras, eps: float = DEPTH_EPS, cells: int = 32
) -> torch.Tensor:
    """A permutation of the points (Q,) by frame, first camera that sees them and a cell of its
    image: the attention kernel's own pair order, so that the rows it reads follow each other."""
    _require()
    return torch.ops.osp.locality_order(points, frame, *_camera_args(cameras, eps), int(cells))


def visible_any(
    points: torch.Tensor, frame: torch.Tensor, cameras: Cameras, limits: torch.Tensor, eps: float = DEPTH_EPS
) -> torch.Tensor:
    """(Q,) bool: some camera of its frame sees the point inside `limits` (B * N, 2), the
    (height, width) of each camera's picture within the image (the rest is padding)."""
    _require()
    return torch.ops.osp.visible_any(points, frame, *_camera_args(cameras, eps), limits)


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m osp_model.fused_attention build|status`: build ahead of time, or report."""
    import argparse
    import time

    p = argparse.ArgumentParser(prog="python -m osp_model.fused_attention", description=main.__doc__)
    p.add_argument("command", choices=["build", "status"])
    p.add_argument("--verbose", action="store_true")
    p.add_argument("--strict", action="store_true", help="exit 1 when the build fails (default: warn, exit 0)")
    args = p.parse_args(argv)
    if args.command == "status":
        print(f"osp extension: {status()}")
        return 0 if load() else 1
    if library_path().exists():
        _drop_stale_builds()
        print(f"osp extension: up to date ({library_path()})")
        return 0
    t = time.perf_counter()
    try:
        path = build(verbose=args.verbose)
    except (RuntimeError, OSError, ImportError) as exc:
        # No compiler, no headers: osp runs on the hit path, so setup goes on.
        print(f"osp extension: NOT built ({type(exc).__name__}: {str(exc)[-2000:]}); osp falls back to the hit path")
        return 1 if args.strict else 0
    print(f"osp extension: built {path} in {time.perf_counter() - t:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
