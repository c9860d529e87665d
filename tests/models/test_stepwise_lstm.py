"""StepwiseLSTM: PyTorch's LSTMCell values and gradients, with each weight gradient formed once."""
from __future__ import annotations

import torch

from src.models.stepwise_lstm import StepwiseLSTM


def _run(step, xs, keep):
    """A sequence whose input feeds back the previous output (as SAVN's action distribution
    does) and whose state is cut where keep is 0 (an episode start)."""
    h = c = torch.zeros(xs.shape[1], 8, dtype=xs.dtype)
    outs = []
    for t in range(len(xs)):
        h, c = h * keep[t], c * keep[t]
        h, c = step(xs[t] + torch.tanh(h[:, :1]), (h, c))
        outs.append(h)
    return torch.stack(outs)


def test_values_and_gradients_equal_lstmcell_across_an_episode_cut():
    torch.manual_seed(0)
    cell = torch.nn.LSTMCell(20, 8).double()
    torch.nn.init.normal_(cell.bias_ih)  # non-zero biases, so that they are checked too
    xs = torch.randn(6, 3, 20, dtype=torch.float64, requires_grad=True)
    keep = torch.ones(6, 3, 1, dtype=torch.float64)
    keep[3, 1] = 0.0  # env 1 starts a new episode at t = 3
    weights = torch.randn(6, 3, 8, dtype=torch.float64)
    ref = _run(cell, xs, keep)
    got = _run(StepwiseLSTM(cell), xs, keep)
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    params = [xs, *cell.parameters()]
    g_ref = torch.autograd.grad((ref * weights).sum(), params)
    g_got = torch.autograd.grad((got * weights).sum(), params)
    for name, a, b in zip(["x", "weight_ih", "weight_hh", "bias_ih", "bias_hh"], g_got, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12, msg=name)


def test_steps_outside_the_loss_add_nothing_and_no_grad_gives_the_same_values():
    torch.manual_seed(1)
    cell = torch.nn.LSTMCell(5, 8).double()
    xs = torch.randn(4, 2, 5, dtype=torch.float64)
    keep = torch.ones(4, 2, 1, dtype=torch.float64)
    out = _run(StepwiseLSTM(cell), xs, keep)
    (g,) = torch.autograd.grad(out[1].sum(), [cell.weight_ih])  # steps 2 and 3 are not in the loss
    (g_ref,) = torch.autograd.grad(_run(cell, xs, keep)[1].sum(), [cell.weight_ih])
    torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-12)
    with torch.no_grad():
        assert torch.equal(_run(StepwiseLSTM(cell), xs, keep), out.detach())
