"""The fused hit-pair attention on CUDA: Triton kernels, forward and backward.

The same computation and arguments as the CPU extension (`fused_attention.hits_attention`
dispatches here for CUDA tensors): one program per block of pairs and one head samples the
four bilinear taps of every (level, point), weights them (softmax of the raw logits in the
kernel) and accumulates a (pairs x channels) tile, nothing per sample is materialised. The
backward writes per-pair gradients of offsets, weights and uv, and adds the value gradient
with atomics. Triton ships with the CUDA builds of torch; nothing is compiled ahead of time
(Triton compiles on first use and caches under ~/.triton).

It has run under Triton's interpreter on CPU (TRITON_INTERPRET=1, its float64 results equal
the CPU extension's) but, at the time of writing, never on a GPU: `scripts/device_check.sh`
is the check to run where one is lent.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch

try:  # Triton comes with CUDA builds of torch; the CPU build has none.
    import triton
    import triton.language as tl
except ImportError:  # pragma: no cover - depends on the torch build
    triton = None
    tl = None

BLOCK = 32  # pairs per program


def available() -> bool:
    """Whether the fused path can run on a CUDA device here (a GPU and Triton)."""
    return triton is not None and torch.cuda.is_available() and not os.environ.get("OSP_NO_EXTENSION")


def status() -> str:
    """Why the CUDA fused path is or is not available, in one line."""
    if triton is None:
        return "Triton is not installed (it comes with the CUDA builds of torch)"
    if not torch.cuda.is_available():
        return "torch sees no CUDA device"
    if os.environ.get("OSP_NO_EXTENSION"):
        return "OSP_NO_EXTENSION is set"
    return f"Triton {triton.__version__} on {torch.cuda.get_device_name()}"


if triton is not None:

    @triton.jit
    def _softmax_stats(wrow, km, LP: tl.constexpr, LOGITS: tl.constexpr, BLOCK: tl.constexpr, ACC: tl.constexpr):
        m = tl.full((BLOCK,), float("-inf"), ACC)
        z = tl.zeros((BLOCK,), ACC)
        if LOGITS:
            for s in tl.static_range(LP):
                m = tl.maximum(m, tl.load(wrow + s, mask=km, other=0.0).to(ACC))
            for s in tl.static_range(LP):
                z += tl.exp(tl.load(wrow + s, mask=km, other=0.0).to(ACC) - m)
        return m, z

    @triton.jit
    def _weight(wrow, s, km, m, z, LOGITS: tl.constexpr, ACC: tl.constexpr):
        a = tl.load(wrow + s, mask=km, other=0.0).to(ACC)
        if LOGITS:
            a = tl.exp(a - m) / z
        return a

    @triton.jit
    def _location(orow, s, km, u, v, wl, hl):
        # Pixel coordinates, clamped just outside the map (NaN becomes -2): no tap there.
        x = u * wl + tl.load(orow + 2 * s, mask=km, other=0.0) - 0.5
        y = v * hl + tl.load(orow + 2 * s + 1, mask=km, other=0.0) - 0.5
        x = tl.where(x > -2.0, x, -2.0)
        x = tl.where(x < wl + 1.0, x, wl + 1.0)
        y = tl.where(y > -2.0, y, -2.0)
        y = tl.where(y < hl + 1.0, y, hl + 1.0)
        return x, y

    @triton.jit
    def _fwd_kernel(
        value, shp, cam, point, uv, off, off_stride, wts, w_stride, out, K, S,
        H: tl.constexpr, D: tl.constexpr, DP: tl.constexpr, L: tl.constexpr, P: tl.constexpr,
        LOGITS: tl.constexpr, BLOCK: tl.constexpr, ACC: tl.constexpr,
    ):  # fmt: skip
        k = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
        h = tl.program_id(1)
        km = k < K
        d = tl.arange(0, DP)
        dm = d < D
        c = tl.load(cam + k, mask=km, other=0).to(tl.int64)
        q = tl.load(point + k, mask=km, other=0).to(tl.int64)
        u = tl.load(uv + 2 * k, mask=km, other=0.0)
        v = tl.load(uv + 2 * k + 1, mask=km, other=0.0)
        wrow = wts + q * w_stride + h * (L * P)
        orow = off + q * off_stride + h * (L * P * 2)
        m, z = _softmax_stats(wrow, km, L * P, LOGITS, BLOCK, ACC)
        base = value + c * (S * H * D) + h * D
        acc = tl.zeros((BLOCK, DP), ACC)
        for lvl in tl.static_range(L):
            hl = tl.load(shp + 3 * lvl)
            wl = tl.load(shp + 3 * lvl + 1)
            st = tl.load(shp + 3 * lvl + 2)
            for p in tl.static_range(P):
                s = lvl * P + p
                a = _weight(wrow, s, km, m, z, LOGITS, ACC)
                x, y = _location(orow, s, km, u, v, wl.to(u.dtype), hl.to(u.dtype))
                x0f = tl.floor(x)
                y0f = tl.floor(y)
                fx = x - x0f
                fy = y - y0f
                x0 = x0f.to(tl.int32)
                y0 = y0f.to(tl.int32)
                for t in tl.static_range(4):
                    xi = x0 + (t % 2)
                    yi = y0 + (t // 2)
                    ok = km & (xi >= 0) & (xi < wl) & (yi >= 0) & (yi < hl)
                    wx = fx if t % 2 == 1 else 1.0 - fx
                    wy = fy if t // 2 == 1 else 1.0 - fy
                    row = (st + yi * wl + xi).to(tl.int64) * (H * D)
                    vals = tl.load(base[:, None] + row[:, None] + d[None, :], mask=ok[:, None] & dm[None, :], other=0.0)
                    acc += (a * wx * wy)[:, None] * vals
        dst = out + k[:, None] * (H * D) + h * D + d[None, :]
        tl.store(dst, acc.to(out.dtype.element_ty), mask=km[:, None] & dm[None, :])

    @triton.jit
    def _bwd_kernel(
        gout, value, gvalue, shp, cam, point, uv, off, off_stride, wts, w_stride, g_off, g_w, g_uv, K, S,
        H: tl.constexpr, D: tl.constexpr, DP: tl.constexpr, L: tl.constexpr, P: tl.constexpr,
        LOGITS: tl.constexpr, NEED_VALUE: tl.constexpr, BLOCK: tl.constexpr, ACC: tl.constexpr,
    ):  # fmt: skip
        k = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
        h = tl.program_id(1)
        km = k < K
        d = tl.arange(0, DP)
        dm = d < D
        c = tl.load(cam + k, mask=km, other=0).to(tl.int64)
        q = tl.load(point + k, mask=km, other=0).to(tl.int64)
        u = tl.load(uv + 2 * k, mask=km, other=0.0)
        v = tl.load(uv + 2 * k + 1, mask=km, other=0.0)
        wrow = wts + q * w_stride + h * (L * P)
        orow = off + q * off_stride + h * (L * P * 2)
        m, z = _softmax_stats(wrow, km, L * P, LOGITS, BLOCK, ACC)
        base = value + c * (S * H * D) + h * D
        gbase = gvalue + c * (S * H * D) + h * D
        go = tl.load(gout + k[:, None] * (H * D) + h * D + d[None, :], mask=km[:, None] & dm[None, :], other=0.0)
        goff_row = g_off + k * (H * L * P * 2) + h * (L * P * 2)
        gw_row = g_w + k * (H * L * P) + h * (L * P)
        guv0 = tl.zeros((BLOCK,), ACC)
        guv1 = tl.zeros((BLOCK,), ACC)
        dot_a = tl.zeros((BLOCK,), ACC)
        for lvl in tl.static_range(L):
            hl = tl.load(shp + 3 * lvl)
            wl = tl.load(shp + 3 * lvl + 1)
            st = tl.load(shp + 3 * lvl + 2)
            for p in tl.static_range(P):
                s = lvl * P + p
                a = _weight(wrow, s, km, m, z, LOGITS, ACC)
                x, y = _location(orow, s, km, u, v, wl.to(u.dtype), hl.to(u.dtype))
                x0f = tl.floor(x)
                y0f = tl.floor(y)
                fx = x - x0f
                fy = y - y0f
                x0 = x0f.to(tl.int32)
                y0 = y0f.to(tl.int32)
                ga = tl.zeros((BLOCK,), ACC)
                gx = tl.zeros((BLOCK,), ACC)
                gy = tl.zeros((BLOCK,), ACC)
                for t in tl.static_range(4):
                    xi = x0 + (t % 2)
                    yi = y0 + (t // 2)
                    ok = km & (xi >= 0) & (xi < wl) & (yi >= 0) & (yi < hl)
                    wx = fx if t % 2 == 1 else 1.0 - fx
                    wy = fy if t // 2 == 1 else 1.0 - fy
                    row = (st + yi * wl + xi).to(tl.int64) * (H * D)
                    mask2 = ok[:, None] & dm[None, :]
                    vals = tl.load(base[:, None] + row[:, None] + d[None, :], mask=mask2, other=0.0)
                    dv = tl.sum(go * vals, axis=1)
                    ga += wx * wy * dv
                    sx = 1.0 if t % 2 == 1 else -1.0
                    sy = 1.0 if t // 2 == 1 else -1.0
                    gx += sx * wy * dv
                    gy += sy * wx * dv
                    if NEED_VALUE:
                        coef = (a * wx * wy)[:, None]
                        tl.atomic_add(gbase[:, None] + row[:, None] + d[None, :], coef * go, mask=mask2)
                gx = gx * a
                gy = gy * a
                tl.store(goff_row + 2 * s, gx, mask=km)
                tl.store(goff_row + 2 * s + 1, gy, mask=km)
                tl.store(gw_row + s, ga, mask=km)
                dot_a += a * ga
                guv0 += gx * wl.to(ACC)
                guv1 += gy * hl.to(ACC)
        if LOGITS:  # softmax backward: dlogit_s = a_s * (da_s - sum_j a_j da_j)
            for s in tl.static_range(L * P):
                a = _weight(wrow, s, km, m, z, LOGITS, ACC)
                ga = tl.load(gw_row + s, mask=km, other=0.0)
                tl.store(gw_row + s, a * (ga - dot_a), mask=km)
        tl.store(g_uv + k * (2 * H) + 2 * h, guv0, mask=km)
        tl.store(g_uv + k * (2 * H) + 2 * h + 1, guv1, mask=km)


def _launch_args(value, level_shapes, offsets, weights):
    c, s, nh, d = value.shape
    nl = len(level_shapes)
    if weights.shape[1] % (nh * nl) or offsets.shape[1] != 2 * weights.shape[1]:
        raise ValueError("offsets / weights columns do not match heads x levels x points")
    npnt = weights.shape[1] // (nh * nl)
    starts, acc = [], 0
    for h, w in level_shapes:
        starts.append(acc)
        acc += int(h) * int(w)
    if acc != s:
        raise ValueError(f"value has {s} keys but the level shapes give {acc}")
    shp = torch.tensor(
        [[int(h), int(w), st] for (h, w), st in zip(level_shapes, starts, strict=True)],
        dtype=torch.int32,
        device=value.device,
    )
    acc = tl.float64 if value.dtype == torch.float64 else tl.float32  # float64: tests, gradcheck
    return shp, dict(S=s, H=nh, D=d, DP=triton.next_power_of_2(d), L=nl, P=npnt, ACC=acc)


def _rows(t: torch.Tensor) -> torch.Tensor:
    return t if t.stride(1) == 1 else t.contiguous()


class _HitsAttentionCuda(torch.autograd.Function):
    @staticmethod
    def forward(ctx, value, level_shapes, cam, point, uv, offsets, weights, logits):
        offsets, weights = _rows(offsets), _rows(weights)
        shp, meta = _launch_args(value, level_shapes, offsets, weights)
        k = cam.shape[0]
        out = value.new_empty(k, meta["H"] * meta["D"])
        if k:
            grid = (triton.cdiv(k, BLOCK), meta["H"])
            _fwd_kernel[grid](
                value, shp, cam, point, uv, offsets, offsets.stride(0), weights, weights.stride(0), out, k,
                LOGITS=bool(logits), BLOCK=BLOCK, **meta,
            )  # fmt: skip
        ctx.save_for_backward(value, shp, cam, point, uv, offsets, weights)
        ctx.meta, ctx.logits = meta, bool(logits)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        value, shp, cam, point, uv, offsets, weights = ctx.saved_tensors
        meta = ctx.meta
        k = cam.shape[0]
        nh, lp = meta["H"], meta["L"] * meta["P"]
        need_value = ctx.needs_input_grad[0]
        g_value = torch.zeros_like(value) if need_value else value.new_empty(1)
        g_off = value.new_empty(k, nh * lp * 2)
        g_w = value.new_empty(k, nh * lp)
        g_uv = value.new_empty(k, nh, 2)
        if k:
            grid = (triton.cdiv(k, BLOCK), nh)
            _bwd_kernel[grid](
                grad_out.contiguous(), value, g_value, shp, cam, point, uv, offsets, offsets.stride(0), weights,
                weights.stride(0), g_off, g_w, g_uv, k, LOGITS=ctx.logits, NEED_VALUE=need_value, BLOCK=BLOCK,
                **meta,
            )  # fmt: skip
        g_offsets = offsets.new_zeros(offsets.shape).index_add_(0, point, g_off) if ctx.needs_input_grad[5] else None
        g_weights = weights.new_zeros(weights.shape).index_add_(0, point, g_w) if ctx.needs_input_grad[6] else None
        return (
            g_value if need_value else None,
            None,
            None,
            None,
            g_uv.sum(1) if ctx.needs_input_grad[4] else None,
            g_offsets,
            g_weights,
            None,
        )


def hits_attention_cuda(
    value: torch.Tensor,
    level_shapes: Sequence[Sequence[int]],
    pair_camera: torch.Tensor,
    pair_point: torch.Tensor,
    pair_uv: torch.Tensor,
    offsets: torch.Tensor,
    weights: torch.Tensor,
    logits: bool = False,
) -> torch.Tensor:
    """`fused_attention.hits_attention` for CUDA tensors (same arguments and result)."""
    if triton is None:
        raise RuntimeError(f"the CUDA fused attention is not available: {status()}")
    shapes = [(int(h), int(w)) for h, w in level_shapes]
    return _HitsAttentionCuda.apply(
        value.contiguous(),
        shapes,
        pair_camera.contiguous(),
        pair_point.contiguous(),
        pair_uv.contiguous(),
        offsets,
        weights,
        bool(logits),
    )
