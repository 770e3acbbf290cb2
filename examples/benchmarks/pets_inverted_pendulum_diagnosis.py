"""Is PETS's InvertedPendulum-v5 failure a model problem or a planning problem?

The PETS loop's planned InvertedPendulum-v5 episodes end with the cart against the rail after
~50-300 steps (``pets_returns.md``). This script removes the model from the question: it
fits the :class:`~torchrl_mbrl.models.DynamicsModel` on ``--transitions`` one-step
transitions from states drawn uniformly over the whole box the task visits (cart
``|x| <= 0.95``, ``|angle| <= 0.2``, ``|v| <= 2``, ``|omega| <= 3``, uniform actions), far more
and better spread data than five episodes give, and then runs one real episode with
:class:`~torchrl_mbrl.planners.PETSPlanner` on that model.

``--wx``/``--wv`` switch to a *changed task objective* (not the env's reward, not PETS):
``alive * (1 - wx * x'^2 - wv * v'^2)``, i.e. a preference for a centred, slow cart.

Run::

    python examples/benchmarks/pets_inverted_pendulum_diagnosis.py --horizon 15
    python examples/benchmarks/pets_inverted_pendulum_diagnosis.py --horizon 30 --wx 0.2 --wv 0.1
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict

from torchrl_mbrl.envs import ModelEnv, get_task
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.planners import PETSPlanner

ENV_ID = "InvertedPendulum-v5"


def box_transitions(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``n`` transitions ``(obs [n, 4], action [n, 1], next_obs [n, 4])`` from uniform states."""
    rng = np.random.default_rng(seed)
    env = gym.make(ENV_ID)
    env.reset(seed=seed)
    obs, act, nxt = [], [], []
    for _ in range(n):
        qpos = np.array([rng.uniform(-0.95, 0.95), rng.uniform(-0.2, 0.2)])
        qvel = np.array([rng.uniform(-2.0, 2.0), rng.uniform(-3.0, 3.0)])
        env.unwrapped.set_state(qpos, qvel)
        a = rng.uniform(-3.0, 3.0, size=1)
        o2 = env.step(a)[0]
        obs.append(np.concatenate([qpos, qvel]))
        act.append(a)
        nxt.append(o2)
    return tuple(torch.tensor(np.array(v), dtype=torch.float32) for v in (obs, act, nxt))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--transitions", type=int, default=20_000)
    p.add_argument("--horizon", type=int, default=15)
    p.add_argument("--iters", type=int, default=3)
    p.add_argument("--candidates", type=int, default=100)
    p.add_argument("--elites", type=int, default=10)
    p.add_argument("--particles", type=int, default=5)
    p.add_argument("--optimizer", choices=("cem", "icem"), default="cem")
    p.add_argument("--wx", type=float, default=0.0, help="centring weight (changed objective)")
    p.add_argument("--wv", type=float, default=0.0, help="cart-speed weight (changed objective)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=1000)
    args = p.parse_args()
    torch.set_num_threads(1)

    task = get_task(ENV_ID)
    if args.wx or args.wv:
        env_reward = task.reward_fn

        def centred(obs: torch.Tensor, action: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
            shaping = 1.0 - args.wx * nxt[..., 0] ** 2 - args.wv * nxt[..., 2] ** 2
            return env_reward(obs, action, nxt) * shaping

        task = dataclasses.replace(task, reward_fn=centred)
    obs, act, nxt = box_transitions(args.transitions, args.seed)
    model = DynamicsModel(
        4, 1, task=task, num_members=5, num_elites=5, hidden_sizes=(200, 200), seed=args.seed
    )
    start = time.perf_counter()
    report = model.fit(obs, act, nxt)
    print(
        f"fit on {args.transitions} box transitions in {time.perf_counter() - start:.0f} s: "
        f"holdout NLL {report.holdout_nll:.2f}, holdout MSE {report.holdout_mse:.4f}"
    )
    planner = PETSPlanner(
        ModelEnv(model, task, action_low=-3.0, action_high=3.0, seed=args.seed),
        planning_horizon=args.horizon,
        optim_steps=args.iters,
        num_candidates=args.candidates,
        top_k=args.elites,
        num_particles=args.particles,
        optimizer=args.optimizer,
        seed=args.seed,
    )
    env = gym.make(ENV_ID)
    o, _ = env.reset(seed=args.seed + 1)
    xs, ret = [], 0.0
    for _ in range(args.steps):
        td = TensorDict({"observation": torch.as_tensor(o, dtype=torch.float32)}, [])
        o, r, terminated, truncated, _ = env.step(planner(td)["action"].numpy())
        ret += float(r)
        xs.append(float(o[0]))
        if terminated or truncated:
            break
    print(
        f"{args.optimizer}, horizon {args.horizon}, {args.candidates} candidates x "
        f"{args.particles} particles, "
        f"{args.iters} iterations, wx {args.wx}, wv {args.wv}: return {ret:.0f} "
        f"({len(xs)} steps), cart x in [{min(xs):.2f}, {max(xs):.2f}], last obs {np.round(o, 3)}"
    )


if __name__ == "__main__":
    main()
