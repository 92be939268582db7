"""RS-CL loss, soft targets, cutoff augmentations and schedules."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rsclviz.errors import RsclvizError
from rsclviz.model.config import TrainConfig
from rsclviz.train.augment import cutoff
from rsclviz.train.rscl import rscl_loss, soft_dtw, soft_dtw_divergence, soft_targets
from rsclviz.train.schedule import lambda_at, lr_at, warmup_steps


def direct_rscl(z, za, q, tau, beta):
    """The paper's formula with explicit loops, float64."""
    z, za, q = (np.asarray(a, np.float64) for a in (z, za, q))
    b = len(z)
    cos = lambda a, c: a @ c / (np.linalg.norm(a) * np.linalg.norm(c))  # noqa: E731
    total = 0.0
    for i in range(b):
        wd = [math.exp(-np.linalg.norm(q[i] - q[k]) / beta) for k in range(b)]
        den = sum(math.exp(cos(z[i], za[k]) / tau) for k in range(b))
        for j in range(b):
            w = wd[j] / sum(wd)
            total += -w * math.log(math.exp(cos(z[i], za[j]) / tau) / den)
    return total / b


def test_hand_checked_two_sample_batch():
    # z_i = z~_i = unit vectors e_i; tau = 1; q = 0, 1; beta = 1.
    z = torch.eye(2)
    q = torch.tensor([[0.0], [1.0]])
    w = soft_targets("state", beta=1.0, state=q)
    e = math.e
    w_self, w_other = 1 / (1 + 1 / e), (1 / e) / (1 + 1 / e)
    assert torch.allclose(w, torch.tensor([[w_self, w_other], [w_other, w_self]]), atol=1e-6)
    # logits = identity; log softmax: self 1 - log(e + 1), other -log(e + 1)
    expected = -(w_self * (1 - math.log(e + 1)) + w_other * (-math.log(e + 1)))
    assert float(rscl_loss(z, z, w, tau=1.0)) == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_loss_equals_direct_formula(seed):
    g = torch.Generator().manual_seed(seed)
    z, za, q = torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g), torch.randn(5, 4, generator=g)
    w = soft_targets("state", beta=0.7, state=q)
    got = float(rscl_loss(z, za, w, tau=0.2))
    assert got == pytest.approx(direct_rscl(z, za, q, 0.2, 0.7), rel=1e-5)


def test_identity_targets_reduce_to_infonce():
    g = torch.Generator().manual_seed(3)
    z, za = torch.randn(6, 4, generator=g), torch.randn(6, 4, generator=g)
    w = soft_targets("none", batch_size=6)
    assert torch.equal(w, torch.eye(6))
    logits = F.normalize(z, dim=1) @ F.normalize(za, dim=1).T / 0.2
    infonce = F.cross_entropy(logits, torch.arange(6))
    assert float(rscl_loss(z, za, w, 0.2)) == pytest.approx(float(infonce), rel=1e-6)


def test_small_beta_gives_one_hot_targets():
    q = torch.randn(8, 10, generator=torch.Generator().manual_seed(4))   # all distinct
    w = soft_targets("state", beta=1e-4, state=q)
    assert torch.allclose(w, torch.eye(8), atol=1e-6)
    assert torch.allclose(soft_targets("state", beta=1.0, state=q).sum(1), torch.ones(8))


def test_next_action_targets_use_the_next_action():
    a = torch.tensor([[0.0, 0.0], [3.0, 4.0], [0.0, 0.1]])
    w = soft_targets("next_action", beta=1.0, next_action=a, state=torch.zeros(3, 1))
    d01 = 5.0
    assert float(w[0, 1] / w[0, 0]) == pytest.approx(math.exp(-d01), rel=1e-5)


def test_soft_dtw_matches_tslearn():
    tslearn = pytest.importorskip("tslearn.metrics")
    g = torch.Generator().manual_seed(5)
    x, y = torch.randn(3, 16, 7, generator=g), torch.randn(2, 16, 7, generator=g)
    ours = soft_dtw(x, y, gamma=10.0)
    for i in range(3):
        for j in range(2):
            ref = tslearn.soft_dtw(x[i].numpy().astype(np.float64), y[j].numpy().astype(np.float64), gamma=10.0)
            assert float(ours[i, j]) == pytest.approx(ref, rel=1e-6)
    div = soft_dtw_divergence(x, 10.0)
    assert torch.allclose(torch.diagonal(div), torch.zeros(3), atol=1e-5) and bool((div >= 0).all())
    w = soft_targets("next_action_seq", beta=1.0, action_seq=x, gamma=10.0)
    assert torch.allclose(w.sum(1), torch.ones(3)) and bool((w.argmax(1) == torch.arange(3)).all())


def test_view_cutoff_zeroes_exactly_one_view_per_sample():
    slices = [(4, 10), (10, 16), (16, 22)]
    tokens = torch.rand(32, 22, 5) + 0.5          # strictly positive: zeros are only cutoffs
    aug, keep = cutoff(tokens, "view", slices, generator=torch.Generator().manual_seed(0))
    seen = set()
    for i in range(32):
        zero_rows = (aug[i] == 0).all(dim=1)
        cut = [v for v, (s, e) in enumerate(slices) if bool(zero_rows[s:e].all())]
        assert len(cut) == 1
        s, e = slices[cut[0]]
        assert int(zero_rows.sum()) == e - s                     # nothing else zeroed
        untouched = torch.ones(22, dtype=torch.bool)
        untouched[s:e] = False
        assert torch.equal(aug[i, untouched], tokens[i, untouched])
        seen.add(cut[0])
    assert seen == {0, 1, 2}


def test_view_cutoff_is_the_same_for_a_sample_whatever_the_split():
    slices = [(0, 3), (3, 6)]
    tokens = torch.rand(8, 6, 2) + 1
    full, _ = cutoff(tokens, "view", slices, generator=torch.Generator().manual_seed(1))
    part, _ = cutoff(tokens[4:], "view", slices, generator=torch.Generator().manual_seed(1), offset=4, total=8)
    assert torch.equal(full[4:], part)


@pytest.mark.parametrize("kind", ["token", "span", "feature", "none"])
def test_other_cutoffs(kind):
    tokens = torch.rand(6, 20, 8) + 0.5
    aug, _ = cutoff(tokens, kind, [(0, 10), (10, 20)], ratio=0.25, generator=torch.Generator().manual_seed(2))
    zeros = aug == 0
    for i in range(6):
        if kind == "none":
            assert torch.equal(aug, tokens)
        elif kind == "token":
            assert int(zeros[i].all(1).sum()) == 5 and int(zeros[i].sum()) == 5 * 8
        elif kind == "span":
            rows = torch.nonzero(zeros[i].all(1)).flatten()
            assert len(rows) == 5 and int(rows[-1] - rows[0]) == 4
        else:
            cols = zeros[i].all(0)
            assert int(cols.sum()) == 2 and int(zeros[i].sum()) == 2 * 20


def test_schedules():
    total = 100
    assert warmup_steps(total) == 5
    assert lr_at(1, total, 1e-4) == pytest.approx(2e-5)
    assert lr_at(5, total, 1e-4) == pytest.approx(1e-4)
    assert lr_at(total, total, 1e-4) == pytest.approx(0.0, abs=1e-12)
    lrs = [lr_at(s, total, 1e-4) for s in range(5, total + 1)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))
    assert lambda_at(1, total) == pytest.approx(1.0) and lambda_at(total, total) == pytest.approx(0.0, abs=1e-12)
    assert lambda_at(50, total, 0.5, "constant") == 0.5


def test_sum_reduction_is_the_papers_equation_b_times_the_mean():
    """reduction="sum" sums the per-anchor cross-entropies over i (the paper's equation as
    written); it equals B x the mean and so scales the gradient by B; a bad name is an error."""
    g = torch.Generator().manual_seed(0)
    z = torch.randn(6, 4, generator=g, requires_grad=True)
    za = torch.randn(6, 4, generator=g)
    w = torch.softmax(torch.randn(6, 6, generator=g), dim=1)
    mean = rscl_loss(z, za, w, 0.2)
    total = rscl_loss(z, za, w, 0.2, reduction="sum")
    assert torch.allclose(total, 6 * mean)
    (gm,) = torch.autograd.grad(mean, z)
    (gs,) = torch.autograd.grad(rscl_loss(z, za, w, 0.2, reduction="sum"), z)
    assert torch.allclose(gs, 6 * gm, atol=1e-6)
    with pytest.raises(RsclvizError, match="reduction must be"):
        rscl_loss(z, za, w, reduction="median")
    with pytest.raises(RsclvizError, match="rscl_reduction must be"):
        TrainConfig.for_size("tiny", rscl_reduction="max")
