"""Monitor a tiny SmolVLA on a Meta-World task with PFDMonitorWrapper.

    python examples/monitor_metaworld.py --task drawer-open-v3 --shift pos --steps 60

Prints U_t after every step and whether the alarm fired.  The policy is
lerobot's SmolVLA on pfd-gym's tiny SmolVLM; pass --random-weights to use an
untrained one (the default loads the shipped reference policy when present).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import torch

import pfd_gym.envs  # noqa: F401  (registers pfd_gym/MetaWorld-v0)
from pfd_gym import PFD, PFDMonitorWrapper
from pfd_gym.policies import make_policy_from_config, make_processors, tiny_smolvla_config, to_policy_batch


def load_policy(random_weights: bool):
    if not random_weights:
        try:
            from pfd_gym.policies import load_reference_policy

            return load_reference_policy("smolvla_mw4")
        except (ImportError, FileNotFoundError, ValueError) as err:
            print(f"no shipped reference policy ({err}); using random weights")
    config = tiny_smolvla_config()
    pre, post = make_processors(config)
    return make_policy_from_config(config), pre, post


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="drawer-open-v3")
    parser.add_argument("--shift", default="none", choices=["none", "pos", "env", "obj"])
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--sigma", type=float, default=0.5)
    parser.add_argument("--threshold", type=float, default=None, help="alarm threshold (default: none)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--random-weights", action="store_true")
    args = parser.parse_args()

    torch.manual_seed(args.seed)
    policy, pre, post = load_policy(args.random_weights)
    env = gym.make("pfd_gym/MetaWorld-v0", task=args.task, shift=args.shift, max_episode_steps=args.steps)
    env = PFDMonitorWrapper(env, policy, PFD(policy, sigma=args.sigma), threshold=args.threshold)

    policy.reset()
    obs, info = env.reset(seed=args.seed)
    task = info["task"]
    for step in range(1, args.steps + 1):
        action = post(policy.select_action(to_policy_batch(obs, pre, task)))
        obs, reward, terminated, truncated, info = env.step(action[0].numpy())
        print(f"step {step:3d}  inference {info['pfd_inference']:2d}  U_t {info['pfd_score']:.3e}  "
              f"alarm {info['pfd_alarm']}")
        if terminated or truncated:
            episode = info["pfd_episode"]
            print(f"episode over: success={info.get('is_success')}  U_max={episode['max_score']:.3e}  "
                  f"first alarm={episode['first_alarm']}")
            break
    env.close()


if __name__ == "__main__":
    main()
