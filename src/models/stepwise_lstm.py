"""An LSTM cell stepped one time step at a time whose weight gradients are one matmul per sequence.

SAVN's navigation model feeds its previous action distribution back into the LSTM's input, so the
input of step t depends on step t-1's output and the T steps must run one by one. Autograd then
forms each weight's gradient as T separate outer products (for W_ih, [4H, 64*7*7] = 6.4M entries
each) and adds them up: memory-bound, and most of an A3C worker's time. `StepwiseLSTM` computes the
same cell (PyTorch's LSTMCell equations, gates i, f, g, o) but stashes (input, gate gradient) per
step and forms dW = G^T X in one matmul when autograd reaches the weight, after every step's
backward (see `_Gather`). Parameters stay those of the wrapped nn.LSTMCell (same state_dict).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class _Gather(torch.autograd.Function):
    """Passes a weight through; its backward runs after every `_Linear` that used the result
    (autograd's dependency order) and returns their summed weight gradient as one matmul."""

    @staticmethod
    def forward(ctx, weight, stash: list):
        ctx.stash = stash
        ctx.set_materialize_grads(False)
        return weight.view_as(weight)

    @staticmethod
    def backward(ctx, _unused):
        stash, ctx.stash = ctx.stash, None
        if not stash:
            return None, None
        x = torch.cat([s[0] for s in stash])
        g = torch.cat([s[1] for s in stash])
        stash.clear()
        return g.t() @ x, None


class _Linear(torch.autograd.Function):
    """x W^T whose weight gradient is left to `_Gather` (the input's gradient is computed here)."""

    @staticmethod
    def forward(ctx, x, weight, stash: list):
        ctx.save_for_backward(x, weight)
        ctx.stash = stash
        return F.linear(x, weight)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        ctx.stash.append((x, grad))
        return (grad @ weight if ctx.needs_input_grad[0] else None), None, None


class StepwiseLSTM:
    """One sequence's steps of `cell`: call it as cell(x, (h, c)) once per step. `gather=False`:
    plain autograd ops throughout (twice differentiable, as SAVN's inner steps need)."""

    def __init__(self, cell: nn.LSTMCell, gather: bool = True):
        self.cell = cell
        self.track = gather and torch.is_grad_enabled() and cell.weight_ih.requires_grad
        if self.track:
            self.stash_ih, self.stash_hh = [], []
            self.w_ih = _Gather.apply(cell.weight_ih, self.stash_ih)
            self.w_hh = _Gather.apply(cell.weight_hh, self.stash_hh)

    def __call__(self, x: torch.Tensor, hc: tuple) -> tuple:
        cell, (h, c) = self.cell, hc
        if self.track:
            gates = _Linear.apply(x, self.w_ih, self.stash_ih) + _Linear.apply(h, self.w_hh, self.stash_hh)
        else:
            gates = F.linear(x, cell.weight_ih) + F.linear(h, cell.weight_hh)
        gates = gates + (cell.bias_ih + cell.bias_hh)
        i, f, g, o = gates.chunk(4, 1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        return torch.sigmoid(o) * torch.tanh(c), c
