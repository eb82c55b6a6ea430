"""Build the CPU extension for a CPU without AVX-512 and compare its ops with torch's.

`make setup` builds with -march=native, so on this project's machines the AVX-512 kernels
run and the plain-loop fallbacks (`#else` branches, for other x86 and ARM CPUs) would go
untested. Run as a script in a fresh process (the test does): builds into OSP_EXT_DIR with
-march=x86-64-v3 (AVX2, no AVX-512), then prints one JSON object of max differences.
"""

from __future__ import annotations

import json
import sys

import torch

from osp_model import fused_attention as fa

MARCH = "-march=x86-64-v3"


def main() -> int:
    fa.CFLAGS = [MARCH if f == "-march=native" else f for f in fa.CFLAGS if f != "-mprefer-vector-width=512"]
    fa.build()
    if not fa.load():
        print(json.dumps({"error": fa.status()}))
        return 1
    from osp_model.bench import _visible_points, rig_cameras
    from osp_model.decoder import make_hit_pairs
    from osp_model.geometry import project_points
    from osp_model.head import PointHead

    from helpers.attention import perturbed_tiny
    from helpers.tolerance import near_frustum_edge

    torch.manual_seed(0)
    out: dict[str, float] = {}
    x = torch.randn(77, 64)
    head = PointHead(64, 18).eval()
    with torch.inference_mode():
        head.attention = "hits"
        want = head(x)
        head.attention = "fused"
        out["head"] = (head(x) - want).abs().max().item()
    w = torch.randn(144, 64)
    out["sum_linear"] = (fa.sum_linear(x, 2 * x, w) - (3 * x) @ w.t()).abs().max().item()
    got, want_max = fa.class_max(x[:, :18]), x[:, :18].max(-1)
    out["class_max_mismatches"] = int((got[1] != want_max[1]).sum() + (got[0] != want_max[0]).sum())
    model = perturbed_tiny(3)
    cams = rig_cameras(model.cfg, torch.device("cpu"))
    pts = _visible_points(model.cfg, 3000) * 1.3  # some beyond the cameras' view
    frame = torch.zeros(len(pts), dtype=torch.long)
    # The two projections round differently: points within 1e-3 px of an image edge may be
    # seen by one only (helpers/tolerance.py), so the pairs and masks are compared off them.
    k, t = cams.intrinsics[0], cams.cam2ego[0]
    lim = torch.tensor([[150.0, 300.0]] * cams.num_cams)  # pictures smaller than the image
    off_edge = torch.as_tensor(~near_frustum_edge(pts, k, t, cams.image_size))
    off_edge_lim = torch.as_tensor(~near_frustum_edge(pts, k, t, cams.image_size, lim))
    with torch.inference_mode():
        a, b = make_hit_pairs(pts, frame, cams), make_hit_pairs(pts, frame, cams, compiled=True)
        ka, kb = off_edge[a.point], off_edge[b.point]
        same = torch.equal(a.point[ka], b.point[kb]) and torch.equal(a.camera[ka], b.camera[kb])
        out["hit_pairs_uv"] = (a.uv[ka] - b.uv[kb]).abs().max().item() if same else float("inf")
        seen = fa.visible_any(pts, frame, cams, lim)
        proj = project_points(pts, k, t, cams.image_size)
        want = (proj.hit & (proj.uv[..., 0] < 300) & (proj.uv[..., 1] < 150)).any(0)
        out["visible_any_mismatches"] = int((seen != want)[off_edge_lim].sum())
        out["visible_at_edges"] = int((~off_edge_lim).sum())
        out["visible_count"] = int(want.sum())
        memory = model.encode(torch.randn(1, 6, 3, *model.cfg.image_size), cams)
        model.set_attention("hits")
        ref = model.decode(memory, pts[None])[-1][0]
        model.set_attention("fused")  # the kernel, the decoder block, the position MLP
        out["decoder_logits"] = (model.decode(memory, pts[None])[-1][0] - ref).abs().max().item()
        out["predict_probs"] = (
            (model.predict(memory, pts, return_probs=True).probs - ref.softmax(-1)).abs().max().item()
        )
    out["logit_scale"] = ref.abs().max().item()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
