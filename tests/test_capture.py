"""capture(): token layouts, input arguments, stop, and the one-capture-per-batch checks (the
failure modes met with real LeRobot policies: action queues, sequence-first encoders,
denoising loops), on small torch modules with known outputs."""

from __future__ import annotations

from collections import deque

import pytest
import torch
from torch import nn

from rsclviz.errors import RsclvizError
from rsclviz.extract import capture


class SeqFirstPolicy(nn.Module):
    """An ACT-like model: a sequence-first transformer encoder, then a chunk head; `select_action`
    serves actions from a queue and runs the model once per chunk of 4."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.proj = nn.Linear(3, 8)
        layer = nn.TransformerEncoderLayer(8, 2, 16, dropout=0.0)  # batch_first=False: [S, B, D]
        self.encoder = nn.TransformerEncoder(layer, 1, enable_nested_tensor=False)
        self.head = nn.Linear(8, 4)
        self.queue = deque()

    def predict_chunk(self, x):           # x [B, S, 3]
        h = self.encoder(self.proj(x).transpose(0, 1))   # [S, B, 8]
        return self.head(h.mean(dim=0))   # [B, 4]

    def select_action(self, x):
        if not self.queue:
            self.queue.extend(self.predict_chunk(x).T)
        return self.queue.popleft()


def batches(n=3, b=2, s=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(b, s, 3, generator=g) for _ in range(n)]


def test_sequence_first_layout_returns_batch_first_tokens():
    pol = SeqFirstPolicy()
    xs = batches()
    got = capture(pol, "encoder", xs, run=pol.predict_chunk, layout="sequence-first")
    with torch.inference_mode():
        want = torch.cat([pol.encoder(pol.proj(x).transpose(0, 1)).transpose(0, 1) for x in xs])
    assert got.shape == (6, 5, 8) and torch.allclose(got, want, atol=1e-6)
    # a callable layout that does the same
    same = capture(pol, "encoder", xs, run=pol.predict_chunk, layout=lambda t: t.permute(1, 0, 2))
    assert torch.equal(same, got)


def test_wrong_layout_is_caught_by_the_batch_size_check():
    pol = SeqFirstPolicy()
    with pytest.raises(RsclvizError, match="layout='sequence-first'"):
        capture(pol, "encoder", batches(), run=pol.predict_chunk)


def test_action_queue_gives_an_error_that_says_what_to_call():
    pol = SeqFirstPolicy()
    with pytest.raises(RsclvizError, match="did not run for batch 2.*predict_action_chunk"):
        capture(pol, "encoder", batches(), run=pol.select_action, layout="sequence-first")


class DenoisingPolicy(nn.Module):
    """A diffusion-like model: an observation encoder, then a denoiser called 5 times per batch
    with the same global conditioning as a keyword argument."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(1)
        self.obs = nn.Linear(4, 6)
        self.denoiser = Denoiser()
        self.steps_run = 0

    def generate(self, x):                # x [B, 4]
        cond = torch.tanh(self.obs(x))
        a = torch.zeros(x.shape[0], 2)
        for t in range(5):
            a = self.denoiser(a, t, global_cond=cond)
            self.steps_run += 1
        return a


class Denoiser(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(8, 2)

    def forward(self, a, t, global_cond=None):
        return a + self.lin(torch.cat([a, global_cond], dim=1))


def test_input_argument_with_stop_skips_the_denoising_loop():
    pol = DenoisingPolicy()
    xs = [torch.randn(3, 4), torch.randn(2, 4)]
    got = capture(pol, "denoiser", xs, run=pol.generate, argument="global_cond", stop=True)
    with torch.inference_mode():
        want = torch.cat([torch.tanh(pol.obs(x)) for x in xs])
    assert torch.allclose(got, want) and got.shape == (5, 6)
    assert pol.steps_run == 0  # stopped at the first denoiser call of each batch
    pos = capture(pol, "denoiser", xs, run=pol.generate, argument=0, stop=True)
    assert torch.equal(pos, torch.zeros(5, 2))  # positional argument 0: the initial sample


def test_several_calls_per_batch_without_stop_is_an_error():
    pol = DenoisingPolicy()
    with pytest.raises(RsclvizError, match="ran 5 times for batch 1.*stop=True"):
        capture(pol, "denoiser", [torch.randn(3, 4)], run=pol.generate)
    with pytest.raises(RsclvizError, match="without the keyword argument 'cond'"):
        capture(pol, "denoiser", [torch.randn(3, 4)], run=pol.generate, argument="cond", stop=True)


def test_bad_layout_name_and_no_batches():
    pol = SeqFirstPolicy()
    with pytest.raises(RsclvizError, match="layout must be one of"):
        capture(pol, "encoder", batches(), run=pol.predict_chunk, layout="time-first")
    with pytest.raises(RsclvizError, match="no batches"):
        capture(pol, "encoder", [], run=pol.predict_chunk)


def test_batch_size_is_only_checked_when_the_batch_says_it():
    """A dict batch whose arrays disagree on their first dim (a GR00T observation: one video
    frame, a 16-step action chunk) is not checked; one whose arrays agree is."""
    pol = SeqFirstPolicy()
    x = batches(n=1)[0]                                 # [2, 5, 3]
    run = lambda b: pol.predict_chunk(b["x"])           # noqa: E731
    ok = capture(pol, "encoder", [{"x": x, "chunk": torch.zeros(16, 7)}], run=run)
    assert ok.shape == (5, 2, 8)                        # not checked: 2 vs 16 samples
    with pytest.raises(RsclvizError, match="batch dimension is not first"):
        capture(pol, "encoder", [{"x": x, "state": torch.zeros(2, 4)}], run=run)
