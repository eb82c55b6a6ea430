"""The kernels' derived weights: made once, made again when their weights change."""

from __future__ import annotations

import torch

from osp_model import inference_weights


def test_transposed_is_kept_until_the_weight_changes() -> None:
    lin = torch.nn.Linear(4, 3)
    first = inference_weights.transposed(lin.weight)
    assert torch.equal(first, lin.weight.detach().t()) and first.is_contiguous()
    assert inference_weights.transposed(lin.weight) is first  # kept
    opt = torch.optim.SGD(lin.parameters(), lr=0.5)
    lin(torch.ones(2, 4)).sum().backward()
    opt.step()  # in place: the version counter moves
    stepped = inference_weights.transposed(lin.weight)
    assert stepped is not first and torch.equal(stepped, lin.weight.detach().t())
    lin.load_state_dict({"weight": torch.zeros(3, 4), "bias": torch.zeros(3)})
    assert inference_weights.transposed(lin.weight).abs().sum() == 0
    lin.weight.data = torch.ones(3, 4)  # new storage
    assert torch.equal(inference_weights.transposed(lin.weight), torch.ones(4, 3))


def test_stacked_and_padded_weights_follow_each_source() -> None:
    a, b = torch.nn.Linear(4, 2), torch.nn.Linear(4, 3)
    both = inference_weights.stacked_transposed([a.weight, b.weight])
    assert both.shape == (4, 5) and torch.equal(both, torch.cat([a.weight, b.weight]).detach().t())
    with torch.no_grad():
        b.weight.add_(1)
    assert torch.equal(inference_weights.stacked_transposed([a.weight, b.weight])[:, 2:], b.weight.detach().t())
    wt, bias = inference_weights.padded_columns(b.weight, b.bias, 16)
    assert wt.shape == (4, 16) and bias.shape == (16,)
    assert torch.equal(wt[:, :3], b.weight.detach().t()) and wt[:, 3:].abs().sum() == 0
    assert torch.equal(bias[:3], b.bias.detach()) and bias[3:].abs().sum() == 0


def test_inference_tensors_and_graphs_are_never_kept() -> None:
    with torch.inference_mode():
        w = torch.randn(3, 4)  # no version counter
    assert inference_weights.transposed(w) is not inference_weights.transposed(w)
    leaf = torch.randn(3, 4, requires_grad=True)
    made = leaf * 2  # part of a graph
    assert inference_weights.transposed(made) is not inference_weights.transposed(made)


def test_a_dropped_weight_takes_its_entry_with_it() -> None:
    lin = torch.nn.Linear(4, 3)
    inference_weights.transposed(lin.weight)
    before = len(inference_weights._kept)
    del lin
    assert len(inference_weights._kept) == before - 1
