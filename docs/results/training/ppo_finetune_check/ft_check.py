"""Does PPO fine-tuning keep a DAgger student's behaviour? (issue 10: "PPO fine-tuning must not lower
the BC policy's ES"). Exports the DAgger snapshot to policy.pt, then runs PPO from it with the given
levers into OUT (policy.pt at the end). Evaluate both with `commnav eval --policy X/policy.pt`.

usage: ft_check.py DAGGER_LAST_PT OUT PPO_STEPS [KEY=VALUE PPOArgs ...]
"""

import sys
from pathlib import Path

from commnav.policies.checkpoint import load_checkpoint
from commnav.policies.ppo import PPOArgs
from commnav.policies.train import export_policy, train


def main():
    src, out, steps = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    kv = dict(a.split("=", 1) for a in sys.argv[4:])
    types = {
        "lr": float,
        "critic_warmup": int,
        "log_std": float,
        "save_every": int,
        "entropy_coef": float,
        "anchor_coef": float,
    }
    args = PPOArgs(**{k: types[k](v) for k, v in kv.items()})
    out.mkdir(parents=True, exist_ok=True)
    start = out.parent / "dagger_snapshot_policy.pt"
    if not start.is_file():
        export_policy(src, start)
    ck = load_checkpoint(start, kind="policy")
    resume = (out / "ppo" / "last.pt").is_file()
    train(
        "ddppo",
        out,
        bc_steps=0,
        ppo_steps=steps,
        ppo_args=args,
        num_envs=4,
        workers=1,
        net_cfg=None,
        _init_state=ck["model"],
        _source=str(start),
        resume=resume,
        force=True,
    )


if __name__ == "__main__":
    main()
