"""Checkpoints: round trip, refusals with clear errors, and the external key maps."""

import itertools
import os
import pickle
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from osp_model.checkpoint import (
    CheckpointError,
    load_external_weights,
    load_model,
    map_official_osp,
    map_torchvision_resnet,
    read_checkpoint,
    save_checkpoint,
)
from osp_model.config import OSPConfig
from osp_model.model import OSP
from osp_ros import assembly

from helpers.model import SMALL
from helpers.strategies import CASES, names_one_of, raises_exactly

CFG = OSPConfig(
    name="ckpt_test",
    depth=18,
    num_levels=4,
    embed_dim=32,
    num_heads=2,
    num_points=2,
    ffn_dim=64,
    pos_feats=8,
    image_size=(64, 96),
)


def test_round_trip(tmp_path):
    torch.manual_seed(0)
    m = OSP(CFG)
    path = tmp_path / "m.pt"
    save_checkpoint(path, m, CFG, meta={"seed": 3, "steps": 10})
    m2, meta = load_model(path)
    assert meta == {"seed": 3, "steps": 10}
    assert m2.cfg == CFG
    for (k, v), (k2, v2) in zip(m.state_dict().items(), m2.state_dict().items(), strict=False):
        assert k == k2 and torch.equal(v, v2)
    with pytest.raises(CheckpointError, match="expected 'tiny'"):
        load_model(path, expect_preset="tiny")


def test_missing_truncated_and_foreign_files(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        read_checkpoint(tmp_path / "nope.pt")
    good = tmp_path / "good.pt"
    save_checkpoint(good, OSP(CFG), CFG)
    data = good.read_bytes()
    bad = tmp_path / "trunc.pt"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        read_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="not an osp checkpoint"):
        read_checkpoint(other)


class _Evil:
    def __reduce__(self):
        return (exec, ("open('/tmp/osp_pwned', 'w').write('x')",))


def test_pickle_with_code_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": "osp", "version": 1, "config": CFG.to_dict(), "model": {}, "payload": _Evil()}, path)
    with pytest.raises(CheckpointError, match="arbitrary code"):
        read_checkpoint(path)
    raw = tmp_path / "evil.pkl"
    raw.write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(CheckpointError):
        read_checkpoint(raw)
    import os

    assert not os.path.exists("/tmp/osp_pwned")


def test_wrong_shapes_for_preset_are_refused(tmp_path):
    m = OSP(CFG)
    path = tmp_path / "m.pt"
    torch.save(
        {
            "format": "osp",
            "version": 1,
            "config": CFG.replace(embed_dim=64, ffn_dim=128).to_dict(),
            "model": m.state_dict(),
        },
        path,
    )
    with pytest.raises(CheckpointError, match="do not fit"):
        load_model(path)


def _official_state_dict(cfg: OSPConfig) -> dict:
    """A state dict spelled the way the official hustvl/osp (mmdet3d) model names it."""
    ours = OSP(cfg).state_dict()
    sd = {}
    for k, v in ours.items():
        if k.startswith("backbone.resnet."):
            sd["img_backbone." + k[len("backbone.resnet.") :]] = torch.randn_like(v.float()).to(v.dtype)
            if k.endswith("running_var"):
                sd["img_backbone." + k[len("backbone.resnet.") : -len("running_var")] + "num_batches_tracked"] = (
                    torch.tensor(0)
                )
    e, f = cfg.embed_dim, cfg.ffn_dim
    for i, c in enumerate((128, 256, 512)):
        sd[f"img_neck.lateral_convs.{i}.conv.weight"] = torch.randn(e, c, 1, 1)
        sd[f"img_neck.lateral_convs.{i}.conv.bias"] = torch.randn(e)
    for i in range(cfg.num_levels):
        sd[f"img_neck.fpn_convs.{i}.conv.weight"] = torch.randn(e, e, 3, 3)
        sd[f"img_neck.fpn_convs.{i}.conv.bias"] = torch.randn(e)
    head = "pts_bbox_head."
    sd[head + "query_embedding.0.weight"] = torch.randn(e, 3 * cfg.pos_feats)
    sd[head + "query_embedding.0.bias"] = torch.randn(e)
    sd[head + "query_embedding.2.weight"] = torch.randn(e, e)
    sd[head + "query_embedding.2.bias"] = torch.randn(e)
    enc = head + "transformer.encoder."
    sd[enc + "sampling_offsets_3d.weight"] = torch.randn(3, e)
    sd[enc + "sampling_offsets_3d.bias"] = torch.randn(3)
    hlp = cfg.num_heads * cfg.num_levels * cfg.num_points
    for n in range(cfg.num_layers):
        lay = f"{enc}layers.{n}."
        da = lay + "attentions.0.deformable_attention."
        sd[da + "sampling_offsets.weight"] = torch.randn(hlp * 2, e)
        sd[da + "sampling_offsets.bias"] = torch.randn(hlp * 2)
        sd[da + "attention_weights.weight"] = torch.randn(hlp, e)
        sd[da + "attention_weights.bias"] = torch.randn(hlp)
        sd[da + "value_proj.weight"] = torch.randn(e, e)
        sd[da + "value_proj.bias"] = torch.randn(e)
        sd[lay + "attentions.0.output_proj.weight"] = torch.randn(e, e)
        sd[lay + "attentions.0.output_proj.bias"] = torch.randn(e)
        for j in (0, 1):
            sd[lay + f"norms.{j}.weight"] = torch.randn(e)
            sd[lay + f"norms.{j}.bias"] = torch.randn(e)
        sd[lay + "ffns.0.layers.0.0.weight"] = torch.randn(f, e)
        sd[lay + "ffns.0.layers.0.0.bias"] = torch.randn(f)
        sd[lay + "ffns.0.layers.1.weight"] = torch.randn(e, f)
        sd[lay + "ffns.0.layers.1.bias"] = torch.randn(e)
    pp = head + "transformer.point_predicter."
    for i, shape in ((0, (e, e)), (1, (e,)), (3, (e, e)), (4, (e,)), (6, (cfg.num_classes, e))):
        sd[pp + f"{i}.weight"] = torch.randn(*shape)
        sd[pp + f"{i}.bias"] = torch.randn(shape[0])
    # Parts of the official model that the point path does not use.
    sd[head + "bev_embedding.weight"] = torch.randn(4, e)
    sd[head + "transformer.predicter.0.weight"] = torch.randn(4, 4)
    return sd


def test_official_key_map_loads_strict(tmp_path):
    sd = _official_state_dict(CFG)
    mapped, skipped = map_official_osp(sd)
    # The BN step counters of the frozen backbone are skipped too (tests/test_official_checkpoint.py).
    assert sorted(k for k in skipped if not k.endswith("num_batches_tracked")) == [
        "pts_bbox_head.bev_embedding.weight",
        "pts_bbox_head.transformer.predicter.0.weight",
    ]
    m = OSP(CFG)
    m.load_state_dict(mapped, strict=True)
    key = "pts_bbox_head.transformer.encoder.layers.2.attentions.0.deformable_attention.sampling_offsets.weight"
    assert torch.equal(m.decoder.layers[2].attn.sampling_offsets.weight, sd[key])  # exact: the map copies
    assert torch.equal(m.head.mlp[6].weight, sd["pts_bbox_head.transformer.point_predicter.6.weight"])
    assert torch.equal(m.decoder.group_offsets.bias, sd["pts_bbox_head.transformer.encoder.sampling_offsets_3d.bias"])
    # Through a file, as a user would, wrapped the mmcv way.
    path = tmp_path / "official.pth"
    torch.save({"state_dict": sd, "meta": {"epoch": 24}}, path)
    assert load_external_weights(OSP(CFG), path, "official", strict=True) == []
    sd["pts_bbox_head.something_new.weight"] = torch.zeros(1)
    with pytest.raises(CheckpointError, match="no mapping: pts_bbox_head.something_new.weight"):
        map_official_osp(sd)


def test_torchvision_resnet_keys_map():
    m = OSP(CFG)
    tv = {
        k[len("backbone.resnet.") :]: v.clone() for k, v in m.state_dict().items() if k.startswith("backbone.resnet.")
    }
    tv["fc.weight"] = torch.zeros(1000, 512)
    tv["fc.bias"] = torch.zeros(1000)
    for k in [k for k in tv if k.endswith("running_mean")]:
        tv[k[: -len("running_mean")] + "num_batches_tracked"] = torch.tensor(7)
    mapped = map_torchvision_resnet(tv)
    assert "backbone.resnet.fc.weight" not in mapped
    res = OSP(CFG).load_state_dict(mapped, strict=False)
    assert not res.unexpected_keys
    assert all(not k.startswith("backbone.resnet.") for k in res.missing_keys)


def test_export_slim_half_checkpoint(tmp_path):
    torch.manual_seed(0)
    m = OSP(CFG)
    full = tmp_path / "full.pt"
    save_checkpoint(full, m, CFG, meta={"seed": 1}, optimizer={"state": {}, "param_groups": []}, step=7)
    from osp_model.checkpoint import export_checkpoint

    slim = export_checkpoint(full, tmp_path / "slim.pt")
    data = read_checkpoint(slim)
    assert "optimizer" not in data and "step" not in data
    assert data["meta"]["seed"] == 1 and data["meta"]["stored_dtype"] == "float16"
    assert all(v.dtype == torch.float16 for v in data["model"].values() if v.is_floating_point())
    m2, _ = load_model(slim)
    w, w2 = m.head.mlp[0].weight, m2.head.mlp[0].weight
    assert w2.dtype == torch.float32 and torch.allclose(w, w2, atol=1e-3) and not torch.equal(w, w2)
    assert slim.stat().st_size < 0.6 * full.stat().st_size


# -- bad input, checkpoints: generated cases (hypothesis; helpers/strategies.py) ----------


@pytest.fixture(scope="module")
def ckpt_dir(tmp_path_factory) -> dict:
    """Small osp-format files (a Linear layer's weights: cheap to damage and re-read), zip and
    legacy, and one real checkpoint of the SMALL test model."""
    d = tmp_path_factory.mktemp("ckpt")
    zip_path, legacy_path, real = d / "small.pt", d / "legacy.pt", d / "real.pt"
    save_checkpoint(zip_path, torch.nn.Linear(3, 2), SMALL, meta={"seed": 1})
    torch.save(
        {"format": "osp", "version": 1, "config": SMALL.to_dict(), "model": torch.nn.Linear(3, 2).state_dict()},
        legacy_path,
        _use_new_zipfile_serialization=False,
    )
    torch.manual_seed(0)
    from osp_model.model import OSP

    save_checkpoint(real, OSP(SMALL), SMALL)
    return {"dir": d, "seeds": [zip_path.read_bytes(), legacy_path.read_bytes()], "real": real, "n": itertools.count()}


_CKPT_REASONS = [
    "truncated or not a torch checkpoint",
    "refused",
    "is not an osp checkpoint",
    "has checkpoint version",
    "lacks '",
    "bad config",
    "'model' is not a state dict",
    "weights do not fit",
]


def _fresh(ckpt_dir: dict, suffix: str = ".pt") -> Path:
    return ckpt_dir["dir"] / f"case{next(ckpt_dir['n'])}{suffix}"


@settings(max_examples=100, **CASES)
@given(
    st.integers(0, 1),
    st.one_of(st.none(), st.floats(0, 0.9999)),
    st.lists(st.tuples(st.floats(0, 0.9999), st.integers(0, 255)), max_size=6),
    st.binary(max_size=16),
)
def test_checkpoint_damaged(ckpt_dir, seed: int, cut, flips, tail: bytes) -> None:
    """Checkpoints cut short, with bytes overwritten or junk appended (zip and legacy torch
    formats): CheckpointError with a reason, from read_checkpoint, load_model and, as
    ConfigError, from the node's loader; never an error from inside torch or zipfile."""
    data = bytearray(ckpt_dir["seeds"][seed])
    for pos, value in flips:
        data[int(pos * len(data))] = value
    if cut is not None:
        data = data[: int(cut * len(data))]
    path = _fresh(ckpt_dir)
    path.write_bytes(bytes(data) + tail)
    try:
        read_checkpoint(path)
    except CheckpointError as exc:
        assert type(exc) is CheckpointError
        names_one_of(str(exc), _CKPT_REASONS)
        if cut is not None and not flips and not tail and seed == 0:
            assert "truncated or not a torch checkpoint" in str(exc)  # a cut zip lacks its directory
    # Whatever read_checkpoint made of it, its 'model' is a Linear layer's: it never loads.
    names_one_of(str(raises_exactly(CheckpointError, load_model, path)), _CKPT_REASONS)
    names_one_of(
        str(raises_exactly(assembly.ConfigError, assembly.load_checkpoint, str(path))), ["cannot load the model: "]
    )


_plain = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-5, 5),
        st.floats(),
        st.text(max_size=4),
        st.sampled_from([torch.zeros(2), torch.ones(1, dtype=torch.int64)]),
    ),
    lambda inner: st.one_of(
        st.lists(inner, max_size=3),
        st.dictionaries(st.one_of(st.text(max_size=3), st.integers(0, 3)), inner, max_size=3),
    ),
    max_leaves=5,
)
# Config fields whose bad values the dataclass checks catch, before any layer is built.
_checked_fields = {
    "depth": st.one_of(st.integers(-3, 200), _plain),
    "fpn_stages": st.one_of(st.lists(st.integers(-2, 6), max_size=4), _plain),
    "num_levels": st.integers(-3, 2),
    "num_heads": st.sampled_from([0, 3, 5, 7]),
    "image_size": st.one_of(st.lists(st.integers(1, 100), min_size=2, max_size=2), _plain),
    "resnet_style": st.one_of(st.text(max_size=5), _plain),
    "scene_range": st.lists(st.floats(), max_size=5),
}


@st.composite
def checkpoint_contents(draw):
    kind = draw(st.sampled_from(["random", "entries", "config"]))
    good = {"format": "osp", "version": 1, "config": SMALL.to_dict(), "model": {"w": torch.zeros(2)}}
    if kind == "random":
        return draw(st.one_of(_plain, st.dictionaries(st.sampled_from(list(good) + ["meta"]), _plain, max_size=5)))
    if kind == "entries":  # one of the four entries missing or replaced by a random value
        key = draw(st.sampled_from(list(good)))
        if draw(st.booleans()):
            del good[key]
        else:
            good[key] = draw(
                _plain.filter(
                    lambda v: not (key == "model" and isinstance(v, dict) and all(isinstance(k, str) for k in v))
                )
            )
        return good
    field = draw(st.sampled_from(sorted(_checked_fields) + ["unknown"]))
    good["config"] = dict(good["config"])
    if field == "unknown":
        good["config"][draw(st.text(min_size=1, max_size=6).filter(lambda k: k not in good["config"]))] = draw(_plain)
    else:
        good["config"][field] = draw(_checked_fields[field])
    return good


@settings(max_examples=60, **CASES)
@given(checkpoint_contents())
def test_checkpoint_random_contents(ckpt_dir, content) -> None:
    """Loadable files whose contents are not an osp checkpoint (anything, entries missing or
    of the wrong type, tensors where strings belong, configs with wrong values or unknown
    keys, num_heads 0): CheckpointError with the reason, no model is built from them."""
    path = _fresh(ckpt_dir)
    torch.save(content, path)
    exc = raises_exactly(CheckpointError, load_model, path)
    names_one_of(str(exc), _CKPT_REASONS[2:])
    assert str(path) in str(exc)


def _marker_call(kind: str, marker: Path):
    return {
        "exec": (exec, (f"open({str(marker)!r}, 'w').write('pwned')",)),
        "eval": (eval, (f"open({str(marker)!r}, 'w')",)),
        "system": (os.system, (f"touch {marker}",)),
        "open": (open, (str(marker), "w")),
        "touch": (Path.touch, (marker,)),
    }[kind]


class _EvilCall:
    def __init__(self, call) -> None:
        self.call = call

    def __reduce__(self):
        return self.call


@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")  # torch's, for protocols 3 to 5
@settings(max_examples=40, **CASES)
@given(
    st.sampled_from(["exec", "eval", "system", "open", "touch"]),
    st.sampled_from(["zip", "legacy", "pickle"]),
    st.integers(0, 5),
    st.sampled_from(["top", "meta", "model", "config", "deep"]),
)
def test_checkpoint_pickle_with_code(ckpt_dir, call: str, how: str, protocol: int, where: str) -> None:
    """A file whose unpickling would call code (exec, eval, os.system, open, Path.touch; at
    the top or nested; torch zip, legacy torch, or plain pickle of any protocol) is refused
    with CheckpointError and the code never runs: its marker file does not appear."""
    marker = ckpt_dir["dir"] / f"pwned{next(ckpt_dir['n'])}"
    evil = _EvilCall(_marker_call(call, marker))
    content = {"format": "osp", "version": 1, "config": SMALL.to_dict(), "model": {}}
    if where == "top":
        content = evil
    elif where == "deep":
        content["meta"] = {"a": [1, {"b": (evil,)}]}
    else:
        content[where] = evil
    path = _fresh(ckpt_dir)
    if how == "pickle":
        path.write_bytes(pickle.dumps(content, protocol=protocol))
    else:
        torch.save(content, path, _use_new_zipfile_serialization=how == "zip")
    for load in (read_checkpoint, load_model):
        exc = raises_exactly(CheckpointError, load, path)
        if how != "pickle" or protocol >= 2:  # protocols 0 and 1 have no header: 'not a torch checkpoint'
            assert "needs arbitrary code to load" in str(exc)
        else:
            assert "truncated or not a torch checkpoint" in str(exc)
    raises_exactly(assembly.ConfigError, assembly.load_checkpoint, str(path))
    assert not marker.exists()


@settings(max_examples=30, **CASES)
@given(st.one_of(st.text(alphabet="abc_.-/ é\x00", min_size=1, max_size=12), st.just("subdir")))
def test_checkpoint_missing_path(ckpt_dir, name: str) -> None:
    """A path with no file (or a directory, or a NUL byte): CheckpointError 'not found', and the
    node's ConfigError 'cannot load the model'."""
    (ckpt_dir["dir"] / "subdir").mkdir(exist_ok=True)
    path = ckpt_dir["dir"] / "missing" / name if name != "subdir" else ckpt_dir["dir"] / name
    exc = raises_exactly(CheckpointError, load_model, path)
    assert str(exc).startswith("checkpoint not found: ")
    exc = raises_exactly(assembly.ConfigError, assembly.load_checkpoint, str(path))
    assert str(exc).startswith("cannot load the model: checkpoint not found")


@settings(max_examples=30, **CASES)
@given(
    st.one_of(st.sampled_from(["tiny", "paper_r101", "test_small ", "TEST_SMALL", ""]), st.text(max_size=10)).filter(
        lambda p: p != SMALL.name
    )
)
def test_checkpoint_wrong_preset(ckpt_dir, preset: str) -> None:
    """A checkpoint of preset test_small loaded where another preset is expected:
    CheckpointError naming both (before any model is built)."""
    path = ckpt_dir["dir"] / "small.pt"
    exc = raises_exactly(CheckpointError, load_model, path, expect_preset=preset)
    assert f"holds preset {SMALL.name!r}, expected {preset!r}" in str(exc)


def test_a_good_checkpoint_loads_after_the_bad_ones(ckpt_dir) -> None:
    """After all of the above, the real checkpoint still loads, by preset and through the node's loader."""
    model, _ = load_model(ckpt_dir["real"], expect_preset=SMALL.name)
    node_model, path = assembly.load_checkpoint(str(ckpt_dir["real"]))
    assert path == str(ckpt_dir["real"]) and model.cfg == node_model.cfg == SMALL
    assert all(
        torch.equal(a, b) for a, b in zip(model.state_dict().values(), node_model.state_dict().values(), strict=False)
    )
