"""A trained policy (`commnav train` / `finetune` checkpoint) behind the one Policy protocol.

`LearnedPolicy.from_checkpoint(path)` rebuilds the network from the checkpoint's config; the instance
declares its `env_spec` (read from the checkpoint, so the eval harness builds the env each learned
policy needs; `requires`, `obs_mode`, `comm_mode`, `privileged` read it), and answers
`reset(seed, map_view)` / `act(obs, info)`. It holds the recurrent state and, for `comm` / `comm-l`,
the held COMM estimate (policies.nets.CommFeature, from the COMM weights embedded in the checkpoint)
between steps. The action is the Gaussian mean clipped to [-1, 1] (deterministic: the same episode
gives the same trajectory).
"""

from __future__ import annotations

from copy import deepcopy
from pathlib import Path

import numpy as np
import torch
from torch import nn

from commnav.policies.base import MapView, Policy
from commnav.policies.nets import COMM_ESTIMATE_KEY, CommFeature, NetConfig, build_actor_critic
from commnav.tasks.env_spec import EnvSpec

__all__ = ["LearnedPolicy", "LearnedPolicyBatch", "row_exact_model"]


class LearnedPolicy(Policy):
    def __init__(self, model, config: dict, comm_estimator=None, source: str = ""):
        # One torch thread: batch-1 inference of a small network never gains from more, and beside
        # busy env workers two threads ran it ~30x slower here (25 ms instead of <1 ms per step).
        torch.set_num_threads(1)
        self.model = model.eval()
        self.config = config
        self.name = config["policy"]
        self.source = source
        env = config["env"]
        # The env it was trained in, from its checkpoint: sda's social encoding reads every human's
        # history (the "target_pose" grant, recorded as privileged); in language mode the bystanders'
        # voice it was trained with (eval defaults to it).
        self.env_spec = EnvSpec.parse(
            env["obs_mode"],
            env["comm_mode"],
            privileged=bool(env["privileged"]),
            verbaliser=config.get("verbaliser") if env["comm_mode"] == "language" else None,
        )
        self.keys = model.keys
        #: The message mask it was trained with (a masked-message twin's): eval's default mask.
        self.training_mask = config.get("message_mask", "")
        self.feature = None
        if COMM_ESTIMATE_KEY in self.keys:
            if comm_estimator is None:
                raise ValueError(f"policy {self.name!r} needs a COMM: its checkpoint lacks the embedded COMM")
            self.comm_estimator = comm_estimator
            self.feature = self.new_feature()
        self.state = None
        self.map_view = None

    @classmethod
    def from_checkpoint(cls, path: Path | str) -> LearnedPolicy:
        from commnav.policies.train import load_policy_checkpoint, spaces_from_shapes

        ck = load_policy_checkpoint(path)
        cfg = ck["config"]
        model = build_actor_critic(
            cfg["policy"], spaces_from_shapes(cfg["obs_shapes"]), NetConfig.from_dict(cfg["net"])
        )
        model.load_state_dict(ck["model"])
        est = None
        if "comm" in ck:
            from commnav.policies.comm_net import CommEstimator, model_from_checkpoint

            est = CommEstimator(model_from_checkpoint(ck["comm"]), {"versions": ck["comm"].get("versions")})
        return cls(model, cfg, est, source=str(path))

    def reset(self, seed: int | None = None, map_view: MapView | None = None) -> None:
        super().reset(seed, map_view)
        self.state = self.model.initial_state(1)
        if self.feature is not None:
            self.feature.reset()

    @torch.no_grad()
    def act(self, obs: dict, info: dict | None = None) -> np.ndarray:
        if self.state is None:
            self.reset()
        if self.feature is not None:
            obs = {**obs, COMM_ESTIMATE_KEY: self.feature(obs)}
        x = {k: torch.as_tensor(self.input(obs, k)[None]) for k in self.keys}
        mean, _, self.state, _ = self.model.forward_step(x, self.state, torch.zeros(1))
        return mean[0].numpy().clip(-1.0, 1.0).astype(np.float32)

    def input(self, obs: dict, key: str) -> np.ndarray:
        """The network input `key` of one observation, float32."""
        if key not in obs:
            raise KeyError(
                f"observation lacks {key!r}: build the env with obs_mode={self.obs_mode!r}, "
                f"comm_mode={self.comm_mode!r}, privileged={self.privileged}"
            )
        return np.asarray(obs[key], dtype=np.float32)

    def new_feature(self) -> CommFeature | None:
        """A fresh held COMM estimate (None for a policy without the comm_estimate input)."""
        if COMM_ESTIMATE_KEY not in self.keys:
            return None
        return CommFeature(self.comm_estimator, self.config.get("task", {}).get("path_length"))

    def batch(self, slots: int) -> LearnedPolicyBatch:
        """This policy over `slots` episodes at once (one forward pass per step): `LearnedPolicyBatch`."""
        return LearnedPolicyBatch(self, slots)


# --- batched inference: one forward pass over many episodes, the same actions as one at a time ----------
class _RowLinear(nn.Module):
    """nn.Linear over a batch of policy rows (dim 0) that gives each row bit for bit what the linear
    gives that row alone. MKL computes a one-row linear as a matrix-vector product, which rounds
    differently (last bits) from the matrix-matrix product of a batch, and a recurrent policy turns that
    into another trajectory. `bmm` with one matrix per row runs each row's own product for most shapes,
    but not all (e.g. 2 outputs): which way a row shape gets is decided on its first use by probing
    (`_bmm_is_row_exact`); the others run row by row."""

    def __init__(self, linear: nn.Linear):
        super().__init__()
        self.linear = linear
        self.use_bmm: dict[tuple[int, ...], bool] = {}  # row shape -> probed

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = tuple(x.shape[1:])
        if shape not in self.use_bmm:
            self.use_bmm[shape] = _bmm_is_row_exact(self.linear, shape)
        return _bmm_linear(self.linear, x) if self.use_bmm[shape] else _rows_linear(self.linear, x)


def _rows_linear(linear: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    return torch.cat([linear(x[i : i + 1]) for i in range(x.shape[0])])


def _bmm_linear(linear: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    n, w = x.shape[0], linear.weight.t()
    y = torch.bmm(x.reshape(n, -1, x.shape[-1]), w.expand(n, *w.shape))
    if linear.bias is not None:
        y = y + linear.bias
    return y.reshape(*x.shape[:-1], w.shape[1])


#: Batch sizes and input scales `_bmm_is_row_exact` probes.
_PROBE_ROWS, _PROBE_SCALES = (2, 5, 16), (0.01, 1.0, 100.0)


@torch.no_grad()
def _bmm_is_row_exact(linear: nn.Linear, row_shape: tuple[int, ...]) -> bool:
    """Whether `_bmm_linear` equals the one-row linear bit for bit on random probes of rows of
    `row_shape` (the BLAS kernel, hence the rounding, follows from the shapes, not the values)."""
    gen = torch.Generator().manual_seed(0)
    for n in _PROBE_ROWS:
        for scale in _PROBE_SCALES:
            x = torch.randn(n, *row_shape, generator=gen) * scale
            if not torch.equal(_bmm_linear(linear, x), _rows_linear(linear, x)):
                return False
    return True


class _RowGRU(nn.Module):
    """One step of a one-layer nn.GRU, as torch's CPU GRU cell computes it (aten RNN.cpp GRUCell: the
    gates summed hidden + input, reset, update, new gate, then (h - n) * z + n), with row-wise linears
    and each row's sigmoid / tanh run as its own loop (`_per_row`)."""

    def __init__(self, gru: nn.GRU):
        super().__init__()
        self.ih = _RowLinear(_linear(gru.weight_ih_l0, gru.bias_ih_l0))
        self.hh = _RowLinear(_linear(gru.weight_hh_l0, gru.bias_hh_l0))

    def forward(self, x: torch.Tensor, h: torch.Tensor):
        x, h0 = x[0], h[0]  # (1, N, H) -> (N, H): one step
        ir, iz, in_ = self.ih(x).chunk(3, 1)
        hr, hz, hn = self.hh(h0).chunk(3, 1)
        reset = _per_row(torch.sigmoid_, hr + ir)
        update = _per_row(torch.sigmoid_, hz + iz)
        new = _per_row(torch.tanh_, in_ + hn * reset)
        h1 = (h0 - new) * update + new
        return h1.unsqueeze(0), h1.unsqueeze(0)


def _per_row(inplace_op, x: torch.Tensor) -> torch.Tensor:
    """`inplace_op` on each row of x (N, W) as on a one-row tensor: torch's element-wise loop vectorises
    32 floats at a time and finishes with scalar code, which rounds transcendental functions differently.
    Over a contiguous (N, W) tensor the rows merge into one loop (another split, when W is not a multiple
    of 32); a row stride of W + 1 keeps one loop of W per row, the split of a one-row call."""
    n, w = x.shape
    padded = x.new_empty(n, w + 1)[:, :w]
    padded.copy_(x)
    return inplace_op(padded)


def _linear(weight: torch.Tensor, bias: torch.Tensor | None) -> nn.Linear:
    lin = nn.Linear(weight.shape[1], weight.shape[0], bias=bias is not None)
    lin.weight, lin.bias = weight, bias
    return lin


class _Rowwise(nn.Module):
    """Any other module (a convolution, a norm): run on each row alone, which is exact by definition."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.module(x[i : i + 1]) for i in range(x.shape[0])])


class _RowLSTM(nn.Module):
    """An LSTM core run on each row alone (dim 1 of its (T, N, H) input and (1, N, H) states): exact by
    definition; the shipped policies use the GRU core (`_RowGRU`)."""

    def __init__(self, lstm: nn.LSTM):
        super().__init__()
        self.lstm = lstm

    def forward(self, x: torch.Tensor, state):
        h, c = state
        outs = [self.lstm(x[:, i : i + 1], (h[:, i : i + 1], c[:, i : i + 1])) for i in range(x.shape[1])]
        out = torch.cat([o for o, _ in outs], dim=1)
        return out, (torch.cat([s[0] for _, s in outs], dim=1), torch.cat([s[1] for _, s in outs], dim=1))


def row_exact_model(model: nn.Module) -> nn.Module:
    """A copy of `model` (the same weights) whose forward over N rows gives each row bit for bit what a
    forward over that row alone gives: linears and the GRU computed row by row (`_RowLinear`,
    `_RowGRU`, `_per_row`), convolutions, norms and an LSTM core looped over rows; the other
    element-wise ops give the same bits in any batch (exact arithmetic, or strided slices that torch
    loops over one element at a time). tests/test_learned.py checks every shipped checkpoint and
    untrained nets of several widths."""
    copy = deepcopy(model)

    def swap(parent: nn.Module) -> None:
        for name, child in parent.named_children():
            if isinstance(child, nn.Linear):
                setattr(parent, name, _RowLinear(child))
            elif isinstance(child, nn.GRU):
                if child.num_layers != 1 or child.bidirectional or not child.bias:
                    raise ValueError("batched inference supports a one-layer GRU core")
                setattr(parent, name, _RowGRU(child))
            elif isinstance(child, nn.LSTM):
                setattr(parent, name, _RowLSTM(child))
            elif isinstance(child, nn.Conv2d | nn.GroupNorm):
                setattr(parent, name, _Rowwise(child))
            else:
                swap(child)

    swap(copy)
    return copy


class LearnedPolicyBatch:
    """`slots` episodes of one LearnedPolicy at once: `reset(slot, seed, map_view)` starts an episode in a
    slot, `act({slot: (obs, info)})` -> {slot: action} with one forward pass over the slots given.
    Each slot's actions are those `LearnedPolicy.act` gives for that episode alone (row_exact_model)."""

    def __init__(self, policy: LearnedPolicy, slots: int):
        if slots < 1:
            raise ValueError(f"slots must be >= 1 (got {slots})")
        self.policy = policy
        self.model = row_exact_model(policy.model).eval()
        self.keys = policy.keys
        self.state = policy.model.initial_state(slots)
        self.features = [policy.new_feature() for _ in range(slots)]

    def slot(self, i: int) -> _BatchSlot:
        """Slot i as a Policy-like object for the one reset protocol (policies/base.py reset_policy)."""
        return _BatchSlot(self, i)

    def reset(self, slot: int, seed: int | None = None, map_view: MapView | None = None) -> None:
        Policy.reset(self.policy, seed, map_view)  # the protocol's checks (seed type, the map grant)
        self.state[slot] = 0.0
        if self.features[slot] is not None:
            self.features[slot].reset()

    @torch.no_grad()
    def act(self, batch: dict[int, tuple[dict, dict]]) -> dict[int, np.ndarray]:
        slots = list(batch)
        obs_list = []
        for s in slots:
            obs = batch[s][0]
            if self.features[s] is not None:
                obs = {**obs, COMM_ESTIMATE_KEY: self.features[s](obs)}
            obs_list.append(obs)
        x = {k: torch.as_tensor(np.stack([self.policy.input(o, k) for o in obs_list])) for k in self.keys}
        index = torch.as_tensor(slots)
        mean, _, state, _ = self.model.forward_step(x, self.state[index], torch.zeros(len(slots)))
        self.state[index] = state
        actions = mean.numpy().clip(-1.0, 1.0).astype(np.float32)
        return {s: actions[i] for i, s in enumerate(slots)}


class _BatchSlot:
    """One slot of a LearnedPolicyBatch: `requires` and `reset(seed, map_view)` (the reset protocol)."""

    def __init__(self, batch: LearnedPolicyBatch, index: int):
        self.batch, self.index = batch, index
        self.requires = batch.policy.requires

    def reset(self, seed: int | None, map_view: MapView | None) -> None:
        self.batch.reset(self.index, seed, map_view)
