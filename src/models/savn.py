"""SAVN, the self-adaptive navigation agent (Wortsman et al. 2019): SAVN's navigation model with a
learned interaction loss, and the policy that adapts the agent's weights during each episode.

The learned loss (`LearnedLoss`, SAVN's `TemporalConvNet(k, [10, 1], kernel_size=2)`) reads the
last k steps' rows [h_t, pi_t] (LSTM hidden state and action distribution), stacked as k input
channels over the 512 + 6 row entries, through two causal dilated 1-d convolutions with leaky
ReLU; the loss is the L2 norm of the output. It never sees a reward, so it can be minimised at test
time. `AdaptingPolicy` runs an episode with fast weights theta_j (SAVN's `savn_train.py` and
`savn_val.py`): theta_0 is the agent's parameters at the episode's start, and after every k steps,
up to `gradient_limit` times, theta_{j+1} = theta_j - inner_lr * grad_theta_j L_learned (SAVN's
`SGD_step`: the learned loss's own parameters are not adapted). With `meta=True` the inner
gradients keep their graph (create_graph), so a loss on the episode's outputs differentiates
back through every inner step to theta_0: the meta-gradient, which also trains the learned loss.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn
from torch.func import functional_call
from torch.nn import functional as F

from src.models.nav_agent import NavigationAgent
from src.envs.obs import map_obs

LEARNED = "learned_loss."  # parameter-name prefix never adapted by an inner step


class LearnedLoss(nn.Module):
    """||TCN(H)||_2 of the rows H [k, F]: conv1d(k -> 10, kernel 2, dilation 1) and conv1d(10 -> 1,
    kernel 2, dilation 2), each causal (left-padded) and followed by leaky ReLU, as SAVN's TCN
    (its blocks' unused second convolution is left out). PyTorch's default initialisation: SAVN
    builds its TCN after `apply(weights_init)` and never calls the TCN's own `init_weights`."""

    def __init__(self, window: int, row_size: int, channels=(10, 1), kernel_size: int = 2):
        super().__init__()
        self.window, self.kernel_size = window, kernel_size
        convs, inputs = [], window
        for i, out in enumerate(channels):
            convs.append(nn.Conv1d(inputs, out, kernel_size, dilation=2 ** i))
            inputs = out
        self.convs = nn.ModuleList(convs)

    def forward(self, rows: torch.Tensor) -> torch.Tensor:
        """rows [k, F] -> the loss, a scalar."""
        x = rows.unsqueeze(0)  # [1, k channels, F]
        for conv in self.convs:
            x = F.leaky_relu(conv(F.pad(x, ((self.kernel_size - 1) * conv.dilation[0], 0))))
        return x.flatten().norm()


class SAVNAgent(NavigationAgent):
    """NavigationAgent plus SAVN's learned loss. Its LSTM runs through plain autograd (no
    StepwiseLSTM), since the inner steps differentiate its gradients again."""

    def __init__(self, *args, adapt_every: int = 6, gradient_limit: int = 4, inner_lr: float = 1e-4, **kwargs):
        super().__init__(*args, **kwargs)
        self.stepwise_grads = False
        self.adapt_every, self.gradient_limit, self.inner_lr = adapt_every, gradient_limit, inner_lr
        self.learned_loss = LearnedLoss(adapt_every, self.hidden_size + self.num_actions)

    def adapted_names(self) -> list:
        """The parameters an inner step changes: all but the learned loss's own."""
        return [n for n, _ in self.named_parameters() if not n.startswith(LEARNED)]

    def episode_policy(self, meta: bool = False) -> "AdaptingPolicy":
        """The policy that adapts this agent's weights during each episode (evaluation: meta=False)."""
        return AdaptingPolicy(self, self.adapt_every, self.gradient_limit, self.inner_lr, meta)


def sgd_step(params: dict, names: list, loss: torch.Tensor, lr: float, create_graph: bool) -> dict:
    """theta - lr * grad_theta loss over `names` (SAVN's SGD_step); other entries are kept as they
    are, and so are parameters the loss does not reach (e.g. the critic's)."""
    grads = torch.autograd.grad(loss, [params[n] for n in names], create_graph=create_graph, allow_unused=True)
    new = dict(params)
    for name, grad in zip(names, grads):
        if grad is not None:
            new[name] = params[name] - lr * grad
            if not create_graph:  # a new leaf: the next inner step differentiates with respect to it
                new[name] = new[name].detach().requires_grad_()
    return new


@dataclass
class _EnvAdaptation:
    """One env's adaptation within its episode: its fast weights (`params`: the shared theta_0 until
    its first inner step), the rows [h_t, pi_t] since its last inner step, its inner-step count, and
    (evaluation) its own last state output and whether an inner step has just cut it."""
    params: dict
    rows: list = field(default_factory=list)
    inner: int = 0
    cut: bool = True
    own: tuple | None = None


class AdaptingPolicy:
    """The agent's policy with per-env fast weights, for a batch of B envs stepped one step at a
    time by the recurrent runner (it is called like the agent, with T = 1).

    Per env: its fast weights (the shared theta_0 at each episode start), the rows [h_t, pi_t] since
    its last inner step, and its inner-step count. Before a step, an env that has run k steps since
    its last inner step (and has fewer than gradient_limit) takes one inner step on the learned
    loss of those rows. Training (meta=True, one env per worker) keeps the episode's whole graph.
    Evaluation (meta=False): the gradients are plain (no graph); an env that still adapts runs
    alone from its own state output, cut at each inner step, so an inner step backpropagates
    through that env's last k steps only; envs that no longer adapt run batched without autograd.
    The agent's own parameters are never changed.
    """

    def __init__(self, agent: SAVNAgent, adapt_every: int, gradient_limit: int, inner_lr: float, meta: bool):
        self.agent, self.k, self.limit, self.lr, self.meta = agent, adapt_every, gradient_limit, inner_lr, meta
        self.theta0 = dict(agent.named_parameters())
        self.names = agent.adapted_names()
        self.envs: list[_EnvAdaptation] = []
        self.learned_losses = []  # every inner step's learned loss (floats), for logging
        self.episode_inner = []   # inner steps of each finished episode

    # the agent's interface that the runner uses
    def parameters(self):
        return self.agent.parameters()

    def initial_state(self, batch_size: int, device=None):
        return self.agent.initial_state(batch_size, device)

    @property
    def inner_steps(self) -> int:
        return sum(self.episode_inner) + sum(e.inner for e in self.envs)

    def _start_episode(self, b: int) -> None:
        if b < len(self.envs):
            if self.envs[b].rows or self.envs[b].inner:  # an episode ran in this env
                self.episode_inner.append(self.envs[b].inner)
            self.envs[b] = _EnvAdaptation(self.theta0)
        else:
            self.envs.append(_EnvAdaptation(self.theta0))

    def adapts(self, b: int) -> bool:
        return self.envs[b].inner < self.limit

    def _adapt(self, b: int) -> None:
        env = self.envs[b]
        with torch.enable_grad():  # also under evaluation's no_grad
            loss = self.agent.learned_loss(torch.stack(env.rows[-self.k:]))
            env.params = sgd_step(env.params, self.names, loss, self.lr, create_graph=self.meta)
        self.learned_losses.append(float(loss.detach()))
        env.inner += 1
        env.rows, env.cut = [], True

    def _weights(self, b: int):
        """Which fast weights env b acts with: the shared theta_0 (None) or its own (b)."""
        return None if self.envs[b].params is self.theta0 else b

    def __call__(self, obs, prev_action, prev_reward, first, state, dropout_masks=None) -> dict:
        B = first.shape[1]
        for b in range(B):
            if b >= len(self.envs) or bool(first[0, b]):
                self._start_episode(b)
            elif len(self.envs[b].rows) >= self.k and self.adapts(b):
                self._adapt(b)
        if self.meta:  # training (one env per worker): the whole episode's graph is kept
            groups = {}  # envs on the same weights run batched: those still on theta_0, each adapted one alone
            for b in range(B):
                groups.setdefault(self._weights(b), []).append(b)
            runs = [(idx, True, state) for idx in groups.values()]
        else:
            # Evaluation: an env that still adapts runs alone, from its own state output, so its
            # graph holds only its own steps since its last inner step (a batched forward would
            # tie every env's history together, and each inner step would backpropagate through
            # all of it); the others run batched per weights, without autograd.
            runs = [([b], True, self._own_state(b, state)) for b in range(B) if self.adapts(b)]
            frozen = {}
            for b in range(B):
                if not self.adapts(b):
                    frozen.setdefault(self._weights(b), []).append(b)
            runs += [(idx, False, tuple(s.detach() for s in state)) for idx in frozen.values()]
            for env in self.envs[:B]:
                env.cut = False
        parts, order = [], []
        for idx, grad, env_state in runs:
            with torch.set_grad_enabled(grad):
                out = self._forward(self.envs[idx[0]].params, idx, B, obs, prev_action, prev_reward, first, env_state,
                                    dropout_masks)
                if grad:
                    h, p = out["state"][0][0], out["state"][2][0]
                    for i, b in enumerate(idx):
                        if self.adapts(b):
                            self.envs[b].rows.append(torch.cat([h[i], p[i]]))
                    if not self.meta:
                        self.envs[idx[0]].own = out["state"]
            parts.append(out)
            order += idx
        return parts[0] if len(parts) == 1 else _merge(parts, order)

    def _own_state(self, b: int, state) -> tuple:
        """Env b's state input: its own last output (with its graph) within a window, else the
        runner's (detached): at an episode start, or where an inner step has just cut it."""
        env = self.envs[b]
        if env.own is None or env.cut:
            return tuple(s[:, b:b + 1].detach() for s in state)
        return env.own

    def _forward(self, params, idx, B, obs, prev_action, prev_reward, first, state, dropout_masks=None) -> dict:
        """The agent under `params` on the envs `idx`; `state` is theirs already when it has len(idx)
        envs. `dropout_masks` [1, B, ...]: a stored step's masks to replay (see NavigationAgent)."""
        if len(idx) < B:
            index = torch.tensor(idx)
            pick = lambda x: x.index_select(1, index.to(x.device))  # noqa: E731
            obs, prev_action, prev_reward, first = map_obs(pick, obs), pick(prev_action), pick(prev_reward), pick(first)
            if state[0].shape[1] != len(idx):
                state = tuple(pick(s) for s in state)
            if dropout_masks is not None:
                dropout_masks = pick(dropout_masks)
        return functional_call(self.agent, params, (obs, prev_action, prev_reward, first, state),
                               {"dropout_masks": dropout_masks})


def _merge(parts: list, order: list) -> dict:
    """The groups' outputs (each [1, b_g, ...] along the env axis) as one batch in env order."""
    inverse = torch.argsort(torch.tensor(order))
    merged = {}
    for key in parts[0]:
        if key == "state":
            merged[key] = tuple(torch.cat([p[key][i] for p in parts], 1)[:, inverse] for i in range(len(parts[0][key])))
        else:
            merged[key] = torch.cat([p[key] for p in parts], 1)[:, inverse]
    return merged
