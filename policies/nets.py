"""The learned policies' one network family (docs/TASK.md §11; the paper's "Policy Training").

One actor-critic with switchable inputs, each named config a set of input branches:

| config      | inputs (beyond the base)                                                          |
|-------------|-----------------------------------------------------------------------------------|
| `ddppo`     | base: depth + detector encoder, gps_compass, prev_action, target_identified        |
| `ddppo-int` | + the raw message S (the `comm` vector flattened, with valid and age), no COMM     |
| `sda`       | + every human's last 20 poses (privileged), MLP 80 -> 128 -> 128 pooled over humans |
| `comm`      | + the frozen COMM estimate, PointGoal-like (distance, bearing, age, valid), held   |
| `comm-l`    | the same from COMM_L over the utterance (comm_mode "language")                    |

Encoder (`NetConfig.encoder`): `scan` (CPU default) = the env's obs_mode "scan" columns (`scan_depth`,
`scan_detector` one-hot) into an MLP; `cnn` = a small ResNet with GroupNorm over the depth + detector
images (obs_mode "depth"), as in the paper. Core: GRU (default, 128) or LSTM. Head: Gaussian with a
state-independent learned log-std (init -1) and a critic.

Privileged critic (training only; PPO's ``--ppo critic=privileged``, docs/TRAINING_SETTINGS.md):
:meth:`ActorCritic.use_privileged_critic` adds :class:`PrivilegedCritic`, a separate value head on the
core's output (detached) plus the true state (`target_pose`, `target_identified`, each human's current
relative position from `humans_history`). The actor never reads those keys; the head's weights are
training state only (:func:`deployed_weights` drops them from every exported or loaded policy).

Fusion: the base features go through one linear layer to the core's input width; each extra branch
ends in a linear layer to that same width whose output is *added* before the nonlinearity. Adding (not
concatenating) is what lets `commnav finetune` bolt the COMM branch onto a trained `ddppo` with its last
layer zero-initialised: the loaded policy's outputs are then unchanged at step 0, and no loaded weight
changes shape.

The COMM estimate is stateful (it is held between messages and follows the robot by odometry), so it
is not computed by the network: :class:`CommFeature` turns (gps_compass, the message) into the 4
numbers `comm_estimate`; the training envs run it in their workers (policies.dagger.CommFeatureWrapper),
LearnedPolicy runs it in eval.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from commnav.tasks import comm as comm_lib
from commnav.tasks.env_spec import (
    COMM,
    DEPTH,
    DETECTOR,
    HUMANS_HISTORY,
    PRIVILEGED_OBS_KEYS,
    SCAN_DEPTH,
    SCAN_DETECTOR,
    TARGET_IDENTIFIED,
    TARGET_POSE,
)
from commnav.tasks.frames import relative_pose_floats, to_world_xy

__all__ = [
    "COMM_ESTIMATE_KEY",
    "ENCODERS",
    "POLICY_INPUTS",
    "ActorCritic",
    "CommFeature",
    "NetConfig",
    "PrivilegedCritic",
    "build_actor_critic",
    "deployed_weights",
    "env_requirements",
    "obs_keys",
    "obs_to_tensors",
    "transfer_weights",
]

ENCODERS = ("scan", "cnn")
CORES = ("gru", "lstm")
#: Input branches of each named config (beyond the base encoder + gps_compass + prev_action).
POLICY_INPUTS: dict[str, tuple[str, ...]] = {
    "ddppo": (),
    "ddppo-int": ("message",),
    "sda": ("social",),
    "comm": ("comm_estimate",),
    "comm-l": ("comm_estimate",),
}
#: The observation key the held COMM estimate travels under (distance m, bearing rad, age steps, valid).
COMM_ESTIMATE_KEY = "comm_estimate"
COMM_ESTIMATE_DIM = 4
#: Fixed input scales (metres, steps): inputs of order one without a fitted normaliser.
DIST_SCALE = 0.2  # 1 / 5 m
AGE_SCALE = 0.01  # 1 / 100 steps
AGE_CLIP = 5.0  # ages beyond 500 steps all look "old"
#: The state-dict prefix of the privileged critic's weights (training state, never deployed).
PRIVILEGED_CRITIC_PREFIX = "privileged_critic."


@dataclass(frozen=True)
class NetConfig:
    """Architecture (stored in every checkpoint; rebuilds the same network)."""

    encoder: str = "scan"  #: scan (1-D columns -> MLP, CPU default) | cnn (small ResNet, GroupNorm)
    core: str = "gru"  #: gru | lstm
    hidden: int = 128  #: core width
    embed: int = 128  #: encoder output / branch width
    log_std_init: float = -1.0  #: the Gaussian head's learned log-std starts here
    cnn_channels: tuple[int, ...] = field(default=(16, 32))  #: ResNet stage widths (cnn only)

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"unknown encoder {self.encoder!r}: choose one of {', '.join(ENCODERS)}")
        if self.core not in CORES:
            raise ValueError(f"unknown core {self.core!r}: choose one of {', '.join(CORES)}")
        if self.hidden < 1 or self.embed < 1:
            raise ValueError(f"hidden and embed must be >= 1 (got {self.hidden}, {self.embed})")
        object.__setattr__(self, "cnn_channels", tuple(int(c) for c in self.cnn_channels))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NetConfig:
        return cls(**d)


def check_policy(policy: str) -> None:
    if policy not in POLICY_INPUTS:
        raise ValueError(f"unknown learned policy {policy!r}: choose one of {', '.join(POLICY_INPUTS)}")


def env_requirements(policy: str, net_cfg: NetConfig) -> dict:
    """How the env must be built for this policy: obs_mode, comm_mode, privileged."""
    check_policy(policy)
    return {
        "obs_mode": "scan" if net_cfg.encoder == "scan" else "depth",
        "comm_mode": {"ddppo": "none", "sda": "none", "comm-l": "language"}.get(policy, "structured"),
        "privileged": policy == "sda",
    }


def obs_keys(policy: str, net_cfg: NetConfig) -> tuple[str, ...]:
    """The observation keys the network reads (everything else in obs is ignored)."""
    check_policy(policy)
    keys = [SCAN_DEPTH, SCAN_DETECTOR] if net_cfg.encoder == "scan" else [DEPTH, DETECTOR]
    keys += ["gps_compass", "prev_action", "target_identified"]
    branch_keys = {"message": COMM, "social": HUMANS_HISTORY, "comm_estimate": COMM_ESTIMATE_KEY}
    keys += [branch_keys[b] for b in POLICY_INPUTS[policy]]
    return tuple(keys)


def obs_to_tensors(obs_batch: dict, keys=None, device="cpu") -> dict[str, torch.Tensor]:
    """A batch of observations (dict of arrays, leading axis N) -> dict of float32 tensors.

    ``keys`` picks the entries (default: every array entry; strings such as a language ``comm`` are
    skipped: the COMM_L estimate reaches the network as ``comm_estimate``)."""
    keys = obs_batch.keys() if keys is None else keys
    out = {}
    for k in keys:
        if k not in obs_batch:
            raise KeyError(f"observation lacks {k!r}: build the env with the policy's env_requirements")
        v = np.asarray(obs_batch[k])
        if v.dtype == object or v.dtype.kind in "US":
            continue
        out[k] = torch.as_tensor(v, dtype=torch.float32, device=device)
    return out


# --- encoders ------------------------------------------------------------------------------------------
def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers)


def _detector_onehot(det: torch.Tensor) -> torch.Tensor:
    """Detector classes (0 none, 1 a human, 2 the identified target) -> two indicator channels."""
    return torch.stack([(det > 0.5) & (det < 1.5), det > 1.5], dim=-1).float()


class ScanEncoder(nn.Module):
    """The 1-D scan (W columns of depth + detector class) -> an MLP embedding."""

    def __init__(self, width: int, embed: int):
        super().__init__()
        self.width = width
        self.net = _mlp([3 * width, embed, embed])

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        depth = obs[SCAN_DEPTH]
        det = _detector_onehot(obs["scan_detector"])  # (N, W, 2)
        x = torch.cat([depth.unsqueeze(-1), det], dim=-1).flatten(1)
        return self.net(x)


class _ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        groups = max(1, cout // 8)
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.gn1 = nn.GroupNorm(groups, cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.gn2 = nn.GroupNorm(groups, cout)
        self.skip = (
            nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.GroupNorm(groups, cout))
            if stride != 1 or cin != cout
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.gn1(self.conv1(x)))
        return F.relu(self.gn2(self.conv2(y)) + self.skip(x))


class CNNEncoder(nn.Module):
    """Depth + detector images (H, W, 1) -> a small ResNet with GroupNorm -> an embedding (the paper's)."""

    def __init__(self, height: int, width: int, embed: int, channels: tuple[int, ...]):
        super().__init__()
        blocks, cin = [], 3
        for c in channels:
            blocks.append(_ResBlock(cin, c, stride=2))
            cin = c
        self.body = nn.Sequential(*blocks)
        with torch.no_grad():
            n = self.body(torch.zeros(1, 3, height, width)).numel()
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(n, embed), nn.ReLU())

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        depth = obs[DEPTH][..., 0]  # (N, H, W)
        det = _detector_onehot(obs["detector"][..., 0])  # (N, H, W, 2)
        x = torch.cat([depth.unsqueeze(1), det.permute(0, 3, 1, 2)], dim=1)
        return self.head(self.body(x))


def _pose_features(gps: torch.Tensor) -> torch.Tensor:
    """(dx, dy, dyaw) from the start -> scaled position and the heading as cos/sin."""
    return torch.cat([gps[:, :2] * DIST_SCALE, torch.cos(gps[:, 2:3]), torch.sin(gps[:, 2:3])], dim=1)


class _Branch(nn.Module):
    """An extra input: ``self.net`` ends in a linear layer to the core's input width."""

    def zero_init(self) -> None:
        """Last layer to zero: adding this branch leaves a loaded policy's outputs unchanged (finetune)."""
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)


class MessageBranch(_Branch):
    """`ddppo-int`: the raw encoded message S (tasks.comm.MessageLayout), scaled per field."""

    def __init__(self, dim: int, path_length: int, embed: int, out: int):
        super().__init__()
        layout = comm_lib.message_layout(path_length)
        if layout.dim != dim:
            raise ValueError(f"comm observation has {dim} entries, layout {layout.dim}")
        scale = torch.full((dim,), DIST_SCALE)  # positions in metres
        for name, s in (("valid", 1.0), ("age", AGE_SCALE), ("x_h", 1.0), ("x_t", AGE_SCALE), ("x_d", 1.0)):
            scale[layout[name]] = s
        scale[layout["speaker_pose"].stop - 1] = 1.0  # dyaw in radians
        self.register_buffer("scale", scale)
        self.age = layout["age"].start
        self.net = nn.Sequential(_mlp([dim, embed]), nn.Linear(embed, out))

    def forward(self, obs):
        x = obs[COMM] * self.scale
        x = torch.cat(
            [x[:, : self.age], x[:, self.age : self.age + 1].clamp(max=AGE_CLIP), x[:, self.age + 1 :]], 1
        )
        return self.net(x)


class SocialBranch(_Branch):
    """`sda`: every human's last T poses (robot frame) -> MLP (T*4 -> 128 -> 128), mean over humans."""

    def __init__(self, history: int, embed: int, out: int):
        super().__init__()
        self.net = nn.Sequential(_mlp([history * 4, embed, embed]), nn.Linear(embed, out))

    def forward(self, obs):
        h = obs[HUMANS_HISTORY]  # (N, K, T, 3)
        x = torch.cat([h[..., :2] * DIST_SCALE, torch.cos(h[..., 2:]), torch.sin(h[..., 2:])], dim=-1)
        return self.net(x.flatten(2)).mean(dim=1)


class CommEstimateBranch(_Branch):
    """`comm` / `comm-l`: the held COMM estimate (distance, bearing, age, valid), PointGoal-like."""

    def __init__(self, embed: int, out: int):
        super().__init__()
        self.net = nn.Sequential(_mlp([5, embed]), nn.Linear(embed, out))

    def forward(self, obs):
        e = obs[COMM_ESTIMATE_KEY]
        valid = e[:, 3:4]
        x = torch.cat(
            [
                e[:, 0:1] * DIST_SCALE * valid,
                torch.cos(e[:, 1:2]) * valid,
                torch.sin(e[:, 1:2]) * valid,
                (e[:, 2:3] * AGE_SCALE).clamp(max=AGE_CLIP) * valid,
                valid,
            ],
            dim=1,
        )
        return self.net(x)


class PrivilegedCritic(nn.Module):
    """The value from the core's output and the true state (asymmetric actor-critic, Pinto et al. 2018):
    the target's relative pose (distance, cos/sin bearing, cos/sin relative heading) and whether it is
    identified, and each human's current relative position (distance, cos/sin bearing) through a shared
    per-human MLP, max-pooled (the nearest / most threatening person dominates the risk)."""

    #: Inputs per human and of the target (module doc of this class).
    HUMAN_FEATURES, TARGET_FEATURES = 3, 6

    def __init__(self, hidden: int, embed: int):
        super().__init__()
        self.embed = embed
        self.humans = _mlp([self.HUMAN_FEATURES, embed, embed])
        self.head = nn.Sequential(_mlp([hidden + self.TARGET_FEATURES + embed, embed]), nn.Linear(embed, 1))
        nn.init.orthogonal_(self.head[-1].weight, 1.0)  # as the shared critic's (CleanRL's gain 1)
        nn.init.zeros_(self.head[-1].bias)

    @staticmethod
    def _polar(xy: torch.Tensor) -> torch.Tensor:
        """(..., 2) robot-frame offsets -> (..., 3): scaled distance, cos and sin of the bearing."""
        bearing = torch.atan2(xy[..., 1], xy[..., 0])
        dist = torch.linalg.vector_norm(xy, dim=-1)
        return torch.stack([dist * DIST_SCALE, torch.cos(bearing), torch.sin(bearing)], dim=-1)

    def forward(self, core_out: torch.Tensor, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``core_out`` (..., H) and the obs of the same leading shape -> the value (...)."""
        target = obs[TARGET_POSE]  # (..., 3): dx, dy, dyaw in the robot frame
        heading = target[..., 2:3]
        x = [core_out, self._polar(target[..., :2]), torch.cos(heading), torch.sin(heading)]
        x.append(obs[TARGET_IDENTIFIED])
        now = obs[HUMANS_HISTORY][..., -1, :2]  # (..., K, 2): the newest frame (oldest first)
        if now.shape[-2] == 0:  # no humans: nothing to pool
            x.append(core_out.new_zeros((*core_out.shape[:-1], self.embed)))
        else:
            x.append(self.humans(self._polar(now)).amax(dim=-2))
        return self.head(torch.cat(x, dim=-1)).squeeze(-1)


def deployed_weights(state_dict: dict) -> dict:
    """A policy's weights without the training-only privileged critic (what eval and finetune load)."""
    return {k: v for k, v in state_dict.items() if not k.startswith(PRIVILEGED_CRITIC_PREFIX)}


# --- the actor-critic ----------------------------------------------------------------------------------
class ActorCritic(nn.Module):
    """Encoder + branches -> recurrent core -> Gaussian head (learned log-std) and critic.

    The recurrent state is one tensor (N, state_size): h for a GRU, [h, c] for an LSTM, reset to zero
    where `episode_start` is true before the step that uses it.
    """

    def __init__(self, policy: str, obs_space, net_cfg: NetConfig):
        super().__init__()
        check_policy(policy)
        self.policy, self.net_cfg = policy, net_cfg
        self.keys = obs_keys(policy, net_cfg)
        spaces = obs_space.spaces if hasattr(obs_space, "spaces") else obs_space
        E, H = net_cfg.embed, net_cfg.hidden
        if net_cfg.encoder == "scan":
            self._need(spaces, SCAN_DEPTH, "obs_mode 'scan'")
            self.encoder = ScanEncoder(spaces[SCAN_DEPTH].shape[0], E)
        else:
            self._need(spaces, "depth", "obs_mode 'depth'")
            h, w = spaces[DEPTH].shape[:2]
            self.encoder = CNNEncoder(h, w, E, net_cfg.cnn_channels)
        base = E + 4 + 2 + 1  # encoder, pose (dx, dy, cos, sin), prev_action, target_identified
        self.fuse = nn.Linear(base, H)
        self.branches = nn.ModuleDict()
        for b in POLICY_INPUTS[policy]:
            if b == "message":
                self._need(spaces, "comm", "comm_mode 'structured'")
                dim = spaces["comm"].shape[0]
                self.branches[b] = MessageBranch(dim, (dim - 13) // 3, E, H)
            elif b == "social":
                self._need(spaces, HUMANS_HISTORY, "privileged=True")
                self.branches[b] = SocialBranch(spaces[HUMANS_HISTORY].shape[1], E, H)
            else:
                self.branches[b] = CommEstimateBranch(E, H)
        rnn = nn.GRU if net_cfg.core == "gru" else nn.LSTM
        self.rnn = rnn(H, H)
        self.state_size = H if net_cfg.core == "gru" else 2 * H
        self.actor = nn.Linear(H, 2)
        self.critic = nn.Linear(H, 1)
        self.log_std = nn.Parameter(torch.full((2,), float(net_cfg.log_std_init)))
        #: Training only (PPO's critic=privileged): see use_privileged_critic.
        self.privileged_critic: PrivilegedCritic | None = None
        # Small initial actions and values (CleanRL's layer_init gains for the heads).
        nn.init.orthogonal_(self.actor.weight, 0.01)
        nn.init.zeros_(self.actor.bias)
        nn.init.orthogonal_(self.critic.weight, 1.0)
        nn.init.zeros_(self.critic.bias)

    @staticmethod
    def _need(spaces, key: str, how: str) -> None:
        if key not in spaces:
            raise ValueError(f"observation space lacks {key!r}: build the env with {how} for this policy")

    def zero_init_branch(self, name: str) -> None:
        self.branches[name].zero_init()

    def use_privileged_critic(self, seed: int) -> None:
        """Compute the value with a fresh :class:`PrivilegedCritic` (training only; a no-op if it has one).

        Its weights are drawn from ``seed`` alone (the caller's RNG is left as it was), the shared
        critic head is frozen (it no longer computes the value), and ``keys`` grows by the privileged
        observations, which only the new head reads. The head sees the core's output detached: the
        value loss then never moves the actor's weights (the deployed network), so a warm-started
        student changes by the policy loss alone, and the critic's ~100x larger gradients cannot pull
        the shared features towards what predicts the value *given* the privileged state."""
        if self.privileged_critic is not None:
            return
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            head = PrivilegedCritic(self.net_cfg.hidden, self.net_cfg.embed)
        self.privileged_critic = head.to(self.log_std.device)
        self.critic.requires_grad_(False)
        # The privileged grant's observations (tasks.env_spec), which only the new head reads.
        self.keys = (*self.keys, *(k for k in PRIVILEGED_OBS_KEYS if k not in self.keys))

    def value_head(self) -> nn.Module:
        """The module whose weights fit the value (PPO's critic warm-up trains only these)."""
        return self.critic if self.privileged_critic is None else self.privileged_critic

    def value(self, core_out: torch.Tensor, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The critic's value of the core outputs (..., H); the privileged head also reads ``obs``."""
        if self.privileged_critic is None:
            return self.critic(core_out).squeeze(-1)
        return self.privileged_critic(core_out.detach(), obs)

    # --- pieces ---
    def initial_state(self, n: int) -> torch.Tensor:
        return torch.zeros(n, self.state_size, device=self.log_std.device)

    def features(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Per-step core input (N, H)."""
        x = torch.cat(
            [
                self.encoder(obs),
                _pose_features(obs["gps_compass"]),
                obs["prev_action"],
                obs["target_identified"],
            ],
            dim=1,
        )
        x = self.fuse(x)
        for branch in self.branches.values():
            x = x + branch(obs)
        return F.relu(x)

    def _to_rnn(self, state: torch.Tensor):
        if self.net_cfg.core == "gru":
            return state.unsqueeze(0).contiguous()
        h, c = state.chunk(2, dim=1)
        return (h.unsqueeze(0).contiguous(), c.unsqueeze(0).contiguous())

    def _from_rnn(self, s) -> torch.Tensor:
        if self.net_cfg.core == "gru":
            return s.squeeze(0)
        return torch.cat([s[0].squeeze(0), s[1].squeeze(0)], dim=1)

    def _dist(self, core_out: torch.Tensor) -> torch.distributions.Normal:
        mean = self.actor(core_out)
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))

    # --- the contract (docs/DESIGN.md "Training") ---
    def forward_step(self, obs, state, episode_start):
        """One step: (mean, value, new_state, core_out)."""
        keep = 1.0 - episode_start.float().view(-1, 1)
        x = self.features(obs)
        out, s = self.rnn(x.unsqueeze(0), self._to_rnn(state * keep))
        out = out.squeeze(0)
        return self.actor(out), self.value(out, obs), self._from_rnn(s), out

    def act(self, obs_t, state, episode_start, deterministic: bool = False):
        """-> (action (N, 2), logp (N,), value (N,), new state). The action is unclipped (the env
        clips to [-1, 1]); deterministic = the Gaussian mean."""
        _, value, new_state, out = self.forward_step(obs_t, state, episode_start)
        dist = self._dist(out)
        action = dist.mean if deterministic else dist.sample()
        return action, dist.log_prob(action).sum(-1), value, new_state

    def core_sequence(self, obs_seq, state0, episode_starts_seq) -> torch.Tensor:
        """Core outputs (T, N, H) over a sequence (obs tensors (T, N, ...)), the state reset at every
        episode start. The GRU runs over the stretches between steps where any env starts, so a chunk
        without resets is one cuDNN/MKL call."""
        T, N = episode_starts_seq.shape[:2]
        flat = {k: v.reshape(T * N, *v.shape[2:]) for k, v in obs_seq.items()}
        x = self.features(flat).view(T, N, -1)
        starts = episode_starts_seq.float()
        cuts = [0] + [t for t in range(1, T) if bool(starts[t].any())] + [T]
        state = state0
        outs = []
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            if b <= a:
                continue
            state = state * (1.0 - starts[a].view(-1, 1))
            out, s = self.rnn(x[a:b], self._to_rnn(state))
            state = self._from_rnn(s)
            outs.append(out)
        return torch.cat(outs, dim=0)

    def evaluate_actions(self, obs_seq, state0, episode_starts_seq, actions_seq):
        """-> (logp (T, N), entropy (T, N), value (T, N)) for recurrent minibatches."""
        out = self.core_sequence(obs_seq, state0, episode_starts_seq)
        dist = self._dist(out)
        return dist.log_prob(actions_seq).sum(-1), dist.entropy().sum(-1), self.value(out, obs_seq)

    def action_mean_sequence(self, obs_seq, state0, episode_starts_seq) -> torch.Tensor:
        """The Gaussian means (T, N, 2) over a sequence (DAgger's loss)."""
        return self.actor(self.core_sequence(obs_seq, state0, episode_starts_seq))


def build_actor_critic(policy: str, obs_space, net_cfg: NetConfig | None = None) -> ActorCritic:
    return ActorCritic(policy, obs_space, net_cfg or NetConfig())


# --- the held COMM estimate ----------------------------------------------------------------------------
class CommFeature:
    """The `comm_estimate` input of `comm` / `comm-l`: COMM's estimate of where the target is, from the
    latest message, held between messages and re-expressed in the robot's current frame by odometry
    (gps_compass) -> float32 (distance m, bearing rad, age steps, valid).

    COMM answers in the speaker's frame at the moment it spoke; the message carries the speaker's pose
    relative to the robot at reception, and gps_compass at reception places that robot pose in the
    episode-start frame, where the estimate is kept. `valid` is 0 before the first message and, for
    structured S, when the speaker has not seen the target (x_h = 0: COMM's answer means nothing then;
    COMM_L reads that from the utterance itself, so there valid = a message was heard).
    COMM runs once per message (age 0), so it costs nothing between messages.
    """

    def __init__(self, estimator, path_length: int | None = None):
        self.estimator = estimator
        self.language = estimator.kind == "language"
        self.layout = None if self.language else comm_lib.message_layout(path_length or estimator.path_length)
        self.reset()

    def reset(self) -> None:
        self.point: np.ndarray | None = None  # estimate in the episode-start frame
        self.age = 0
        self.valid = 0.0

    def _new_message(self, obs) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(estimate in speaker frame (3,), speaker pose rel. robot (3,), usable) of a message heard
        this step, else None."""
        if self.language:
            meta = np.asarray(obs["comm_meta"])
            if meta[0] < 0.5 or meta[1] != 0:
                return None
            est = self.estimator.estimate_text(str(obs[COMM]))
            return est, meta[2:5], 1.0
        c = np.asarray(obs[COMM], dtype=np.float32)
        L = self.layout
        if c[L["valid"]][0] < 0.5 or c[L["age"]][0] != 0:
            return None
        from commnav.policies.comm_net import s_fields_from_comm_obs

        est = self.estimator.estimate(s_fields_from_comm_obs(c, L))
        return est, c[L["speaker_pose"]], float(c[L["x_h"]][0] > 0.5)

    def __call__(self, obs) -> np.ndarray:
        gps = tuple(float(v) for v in obs["gps_compass"])
        new = self._new_message(obs)
        if new is not None:
            est, speaker, usable = new
            sx, sy, syaw = (float(v) for v in speaker)
            in_robot = to_world_xy(float(est[0]), float(est[1]), (sx, sy, syaw))  # robot-at-reception frame
            self.point = to_world_xy(float(in_robot[0]), float(in_robot[1]), gps)  # episode-start frame
            self.age, self.valid = 0, usable
        elif self.point is not None:
            self.age += 1
        if self.point is None:
            return np.zeros(COMM_ESTIMATE_DIM, dtype=np.float32)
        rx, ry, _ = relative_pose_floats((float(self.point[0]), float(self.point[1]), 0.0), gps)
        return np.array([math.hypot(rx, ry), math.atan2(ry, rx), self.age, self.valid], dtype=np.float32)


def transfer_weights(model: ActorCritic, state_dict: dict) -> list[str]:
    """`commnav finetune`: load a trained policy's weights into ``model`` (a config with more input
    branches), zero-initialising the branches the source lacks so the loaded behaviour is unchanged at
    step 0. Returns the new branch names. Any other mismatch (another encoder, core or width) is an
    error naming the fix."""
    own = model.state_dict()
    new = sorted({k.split(".")[1] for k in own if k.startswith("branches.") and k not in state_dict})
    for k, v in state_dict.items():
        if k not in own:
            raise ValueError(
                f"the source checkpoint has weight {k!r} that policy {model.policy!r} lacks: fine-tune "
                "from a checkpoint whose inputs are a subset of the target policy's"
            )
        if own[k].shape != v.shape:
            raise ValueError(
                f"weight {k!r} has shape {tuple(v.shape)} in the source but {tuple(own[k].shape)} here: "
                "use the source checkpoint's net config (encoder, core, width)"
            )
    missing = [k for k in own if k not in state_dict and k.split(".")[1] not in new]
    if missing:
        raise ValueError(f"the source checkpoint lacks {missing[:3]}: it is not a policy of this family")
    model.load_state_dict(state_dict, strict=False)
    for b in new:
        model.zero_init_branch(b)
    return new
