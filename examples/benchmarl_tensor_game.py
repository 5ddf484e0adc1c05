"""BenchMARL's QMIX and VDN on a tesseract-mb tensor game, through our PettingZoo export.

For users who want the reference MARL implementations: the stateless tensor game of
Appendix C.3 (``tesseract_mb.tensor_game``) becomes a PettingZoo ``ParallelEnv``
(``tesseract_mb.envs.to_pettingzoo``, one-step episodes), torchrl's ``PettingZooWrapper``
makes it a torchrl env, and a small BenchMARL ``TaskClass`` hands it to BenchMARL's
``Experiment``. Every ``--eval-every`` steps, and at the end, the learnt greedy joint action
(every agent's argmax, no exploration) is scored by the game's true reward as a fraction of
its optimum (the exhaustive maximum of the reward tensor). ``--ours`` also trains
``tesseract_mb.baselines`` (our numpy VDN / QMIX) on the same game for comparison.

Not part of the package, its tests or CI. Install (a separate virtualenv is best: BenchMARL
brings torch and torchrl) and run, from the tesseract-mb checkout::

    python3 -m venv bmvenv && . bmvenv/bin/activate
    pip install -e . benchmarl
    python examples/benchmarl_tensor_game.py --algorithm qmix vdn --seeds 0 1 2 --ours

Set-up: the paper's C.3.1 where BenchMARL lets us, its own defaults elsewhere.

- Set (BenchMARL's default in brackets): Adam lr 0.01 (5e-5) with L2 0.001 as Adam's
  ``weight_decay`` (none); batch 32 (128); epsilon-greedy 0.9 -> 0.05 (0.8 -> 0.01) over
  the first half of the steps (a third); one optimiser step per environment step (1000 per
  6000 frames), collected 10 steps at a time (10 env copies); one hidden layer of 64 ReLU
  units per network ([256, 256], Tanh); one network per agent (shared within the group:
  every agent observes the same constant state, so shared utilities would make all agents
  play the same action index); gamma 0 (0.99): our episodes end by truncation, which
  BenchMARL's TD(0) target bootstraps through, so a one-step game needs gamma 0 for the
  target to be the reward alone; evaluation, loggers and checkpoints off.
- Left at BenchMARL's: Adam eps 1e-6, gradient-norm clipping at 5, soft target updates
  (tau 0.005; unused at gamma 0), squared TD loss, QMIX mixing embedding 32 (pymarl's, and
  our baseline's), a replay buffer of 10^6 steps (it keeps every step, like ours),
  per-agent epsilon-greedy. QMIX's hypernetworks read the env's global state, the one-hot
  of the single state: a constant input, as in our baseline.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch
from benchmarl.algorithms import QmixConfig, VdnConfig
from benchmarl.environments import TaskClass
from benchmarl.experiment import Callback, Experiment, ExperimentConfig
from benchmarl.models import MlpConfig
from torchrl.data import Composite
from torchrl.envs import DTypeCastTransform, PettingZooWrapper
from torchrl.envs.utils import ExplorationType, set_exploration_type

import tesseract_mb as tm
from tesseract_mb.baselines import run_baseline
from tesseract_mb.cp import max_entry
from tesseract_mb.envs import to_pettingzoo

GROUP = "agent"  # torchrl's group name for PettingZoo agents named agent_0 .. agent_{n-1}
ALGORITHMS = {"qmix": QmixConfig, "vdn": VdnConfig}


class TensorGameTask(TaskClass):
    """A tensor game as a BenchMARL task; config: n_agents, n_actions, rank, game_seed."""

    def game(self) -> tm.MMDP:
        c = self.config
        return tm.tensor_game(c["n_agents"], c["n_actions"], c["rank"], rng=c["game_seed"])

    def get_env_fun(self, num_envs, continuous_actions, seed, device):
        game = self.game()
        return lambda: PettingZooWrapper(
            to_pettingzoo(game, episode_length=1),
            categorical_actions=True,
            return_state=True,
            seed=seed,
            device=device,
        )

    def get_env_transforms(self, env):
        # Observations and the state come as int64 one-hots; the networks want floats.
        keys = [(GROUP, "observation"), "state"]
        return [DTypeCastTransform(torch.int64, torch.float32, in_keys=keys)]

    def supports_continuous_actions(self):
        return False

    def supports_discrete_actions(self):
        return True

    def has_render(self, env):
        return False

    def max_steps(self, env):
        return 1

    def group_map(self, env):
        return env.group_map

    def observation_spec(self, env):
        spec = env.observation_spec.clone()
        del spec["state"]
        return spec

    def state_spec(self, env):
        return Composite({"state": env.observation_spec["state"].clone()})

    def action_spec(self, env):
        return env.full_action_spec

    def action_mask_spec(self, env):
        return None

    def info_spec(self, env):
        return None

    @staticmethod
    def env_name():
        return "tesseract_mb"


class GreedyCurve(Callback):
    """Scores the greedy joint action every ``every`` environment steps (after training)."""

    def __init__(self, game: tm.MMDP, optimum: float, every: int) -> None:
        super().__init__()
        self.game, self.optimum, self.every = game, optimum, every
        self.curve: list[tuple[int, float]] = []

    def score(self) -> tuple[list[int], float]:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = self.experiment.policy(self.experiment.test_env.reset())
        joint = td[GROUP, "action"].numpy().astype(np.int64)
        reward = self.game.reward_at(np.zeros(1, dtype=np.int64), joint[None, :])[0]
        return joint.tolist(), float(reward) / self.optimum

    def on_train_end(self, training_td, group):
        if self.experiment.total_frames % self.every == 0:
            self.curve.append((self.experiment.total_frames, self.score()[1]))


def experiment_config(steps: int, frames_per_batch: int, folder: str) -> ExperimentConfig:
    cfg = ExperimentConfig.get_from_yaml()
    cfg.gamma = 0.0
    cfg.lr = 0.01
    cfg.adam_extra_kwargs = {"weight_decay": 0.001}
    cfg.off_policy_train_batch_size = 32
    cfg.off_policy_collected_frames_per_batch = frames_per_batch
    cfg.off_policy_n_envs_per_worker = frames_per_batch  # one step of each copy per batch
    cfg.off_policy_n_optimizer_steps = frames_per_batch  # one training step per env step
    cfg.exploration_eps_init, cfg.exploration_eps_end = 0.9, 0.05
    cfg.exploration_anneal_frames = steps // 2
    cfg.max_n_frames = steps
    cfg.share_policy_params = False
    cfg.evaluation, cfg.render, cfg.loggers, cfg.create_json = False, False, [], False
    cfg.checkpoint_interval, cfg.checkpoint_at_end = 0, False
    cfg.save_folder = folder  # BenchMARL writes its config there
    return cfg


def train(algorithm: str, task: TensorGameTask, args: argparse.Namespace, seed: int) -> tuple:
    """One BenchMARL run: (final greedy joint action, its reward / optimum, curve, seconds)."""
    game = task.game()
    optimum, _ = max_entry(game.reward(0))  # exhaustive over the |U|^n joint actions
    curve = GreedyCurve(game, optimum, args.eval_every)
    model = MlpConfig(num_cells=[64], layer_class=torch.nn.Linear, activation_class=torch.nn.ReLU)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        experiment = Experiment(
            task=task,
            algorithm_config=ALGORITHMS[algorithm].get_from_yaml(),
            model_config=model,
            seed=seed,
            config=experiment_config(args.steps, args.frames_per_batch, folder),
            callbacks=[curve],
        )
        experiment.run()
        joint, frac = curve.score()
    return joint, frac, curve.curve, time.perf_counter() - start


def train_ours(algorithm: str, game: tm.MMDP, args: argparse.Namespace, seed: int) -> tuple:
    """The same game with `tesseract_mb.baselines` (the set-up of docs/figures.md)."""
    optimum, _ = max_entry(game.reward(0))
    start = time.perf_counter()
    res = run_baseline(algorithm, game, steps=args.steps, rng=seed, eval_every=args.eval_every)
    curve = [(int(s), float(r) / optimum) for s, r in zip(res.steps, res.rewards, strict=True)]
    return list(res.action), res.reward / optimum, curve, time.perf_counter() - start


def first_at(curve: list[tuple[int, float]], level: float = 0.95) -> str:
    return next((str(s) for s, r in curve if r >= level), "-")


def report(impl: str, algorithm: str, seed: int, result: tuple) -> None:
    joint, frac, curve, sec = result
    print(
        f"{impl:9}  {algorithm:9}  {seed:4}  {str(joint):19}  {frac:14.3f}"
        f"  {first_at(curve):>11}  {sec:7.0f}",
        flush=True,
    )
    print("  curve (steps:reward/optimum):", " ".join(f"{s}:{r:.3f}" for s, r in curve))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algorithm", nargs="+", choices=sorted(ALGORITHMS), default=["qmix", "vdn"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0], help="game and training seeds")
    p.add_argument("--agents", type=int, default=5)
    p.add_argument("--actions", type=int, default=10)
    p.add_argument("--rank", type=int, default=8, help="the game's CP rank")
    p.add_argument("--steps", type=int, default=10_000, help="environment steps")
    p.add_argument("--frames-per-batch", type=int, default=10)
    p.add_argument("--eval-every", type=int, default=500, help="a multiple of frames-per-batch")
    p.add_argument("--ours", action="store_true", help="also run tesseract_mb.baselines")
    args = p.parse_args()
    torch.set_num_threads(1)  # tiny networks: threads only cost (about 3x on 2 cores)
    print("impl       algorithm  seed  greedy joint action  reward/optimum  first>=0.95  seconds")
    for algorithm in args.algorithm:
        for seed in args.seeds:
            config = {"n_agents": args.agents, "n_actions": args.actions, "rank": args.rank}
            task = TensorGameTask(name=f"tensor_game_{seed}", config={**config, "game_seed": seed})
            report("benchmarl", algorithm, seed, train(algorithm, task, args, seed))
            if args.ours:
                report("ours", algorithm, seed, train_ours(algorithm, task.game(), args, seed))


if __name__ == "__main__":
    main()
