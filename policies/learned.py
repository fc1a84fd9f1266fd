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

from pathlib import Path

import numpy as np
import torch

from commnav.policies.base import MapView, Policy
from commnav.policies.nets import COMM_ESTIMATE_KEY, CommFeature, NetConfig, build_actor_critic
from commnav.tasks.env_spec import EnvSpec

__all__ = ["LearnedPolicy"]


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
        self.feature = None
        if COMM_ESTIMATE_KEY in self.keys:
            if comm_estimator is None:
                raise ValueError(f"policy {self.name!r} needs a COMM: its checkpoint lacks the embedded COMM")
            path_length = config.get("task", {}).get("path_length")
            self.feature = CommFeature(comm_estimator, path_length)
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
        x = {}
        for k in self.keys:
            if k not in obs:
                raise KeyError(
                    f"observation lacks {k!r}: build the env with obs_mode={self.obs_mode!r}, "
                    f"comm_mode={self.comm_mode!r}, privileged={self.privileged}"
                )
            x[k] = torch.as_tensor(np.asarray(obs[k], dtype=np.float32)[None])
        mean, _, self.state, _ = self.model.forward_step(x, self.state, torch.zeros(1))
        return mean[0].numpy().clip(-1.0, 1.0).astype(np.float32)
