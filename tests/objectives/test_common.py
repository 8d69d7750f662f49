"""The helpers every loss shares (torchrl_vfo.objectives.common)."""
from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict

from torchrl_vfo.objectives.common import background_rows, check_finite, num_rows, row_means


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_check_finite_names_the_tensor(bad):
    x = torch.zeros(5)
    x[3] = bad
    with pytest.raises(ValueError, match="The thing contains NaN or inf"):
        check_finite(x, "The thing")


def test_check_finite_accepts_finite_entries_whose_sum_overflows():
    big = torch.full((4,), torch.finfo(torch.float32).max)
    assert torch.isinf(big.sum())  # the fast path's sum overflows: the exact check decides
    check_finite(big, "x")
    check_finite(torch.zeros(0), "x")
    check_finite(torch.tensor([True, False]), "x")


def test_check_finite_on_a_tensor_with_grad_neither_warns_nor_tracks():
    x = torch.randn(4, requires_grad=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_finite(x * 2, "x")


def _flagged(flags):
    flag = torch.tensor(flags).unsqueeze(-1)
    return TensorDict({"is_expert": flag}, [len(flags)])


def test_background_rows_slice_index_and_none():
    rows = background_rows(_flagged([True, True, False, False, False]), "is_expert")
    assert rows == slice(2, 5) and num_rows(rows) == 3
    rows = background_rows(_flagged([False, True, False]), "is_expert")
    assert isinstance(rows, torch.Tensor) and rows.tolist() == [0, 2] and num_rows(rows) == 2
    empty = background_rows(_flagged([True, True]), "is_expert")
    assert num_rows(empty) == 0
    assert background_rows(TensorDict({}, [3]), "is_expert") is None
    with pytest.raises(ValueError, match="must be a bool tensor"):
        background_rows(TensorDict({"is_expert": torch.zeros(3, 1)}, [3]), "is_expert")


def test_row_means_equal_separate_means():
    meta = {"a": torch.randn(7), "b": torch.randn(7), "c": torch.rand(7)}
    out = row_means(meta)
    assert list(out) == ["a", "b", "c"]
    for key, value in meta.items():
        torch.testing.assert_close(out[key], value.mean())
    assert row_means({}) == {}
