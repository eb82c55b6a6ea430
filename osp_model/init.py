"""The official initialisation of the point decoder and head (`init="official"` presets).

hustvl/osp's `TransformerOcc.init_weights` xavier-initialises every parameter of two or more
dimensions of the transformer, then re-initialises only the attentions of BEVFormer's own
classes (`MSDeformableAttention3D`, `TemporalSelfAttention`, `CustomMSDeformableAttention`).
The point decoder's attention is `OccMSDeformableAttention3D`, none of those, so its sampling
offsets and attention weights keep the xavier draw; its biases keep the values its
constructor gave them (the offset fan and zeros), as do the 3D offset layer's. The point
predictor lives in the transformer too (xavier weights, default biases); the query position
MLP lives in the head (`BEVFormerOccHead.query_embedding`), outside `init_weights`, so it
keeps PyTorch's defaults. The camera and level embeddings are drawn from N(0, 1) last.
"""

from __future__ import annotations

from torch import nn


def official_init(decoder: nn.Module, head: nn.Module) -> list[str]:
    """Re-initialise `decoder` (a PointDecoder) and `head` (a PointHead) as the official code
    does; returns the names of the parameters drawn from xavier, for logs and tests."""
    drawn = []
    for prefix, module in (("decoder.", decoder), ("head.", head)):
        for name, p in module.named_parameters():
            if p.dim() > 1 and not name.startswith("pos_encoder.") and "embeds" not in name:
                nn.init.xavier_uniform_(p)
                drawn.append(prefix + name)
    for name in ("cams_embeds", "level_embeds"):
        p = getattr(decoder, name, None)
        if p is not None:
            nn.init.normal_(p)
    return drawn
