"""Peers: established RL / MORL libraries against the project's learner on ``morl-deep-drawing-v0``.

Optional; not part of ``make test``. Needs the ``peers`` extra (``pip install -e .[peers]``):
stable-baselines3 (PPO on the scalar reward H(R, w) at the terminal step) and morl-baselines (GPI-LS,
Envelope Q-learning, EUPG with the harmonic scalarization, PCN). Every algorithm trains ``--episodes``
episodes (5 env steps each) per run on the project's MO-Gymnasium env, with the observation scaled by the
process config's observation ranges (as the project's learner scales its inputs) and the stage over 5.
Single-policy methods (PPO, EUPG) train one run per seed and weight; multi-policy methods (GPI-LS,
Envelope, PCN) train once per seed and are evaluated at each weight. The project's learner (defaults,
``LearnerConfig()``) trains its seeds x weights in lockstep as in ``bench/bench_learning.py``.

Evaluation, the same for every algorithm: the greedy (deterministic) policy on ``--eval-episodes`` fresh
episodes of the vectorized simulator with the friction values of ``evaluate_greedy(seed=99)``; reported
per algorithm and weight: mean H(R, w) per seed as a fraction of the clairvoyant oracle (mean, worst,
per seed, bootstrap CI), of the best open-loop schedule, and the failure rate.

    WANDB_MODE=disabled nice -n 19 python bench/bench_peers.py                      # the full default run
    python bench/bench_peers.py --seeds 1 --episodes 50 --eval-episodes 100         # smoke run
    python bench/bench_peers.py --algorithms project ppo --seeds 2
    python bench/bench_peers.py --report-only                                       # table + figure again

Writes bench/results/peers.json (with the machine, ``bench/machine.py``), results/peers/table.md and
results/peers/figure.png.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import random
import sys
import time
from collections.abc import Callable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
sys.path.insert(0, str(BENCH))
if importlib.util.find_spec("sim_node") is None:  # a checkout without `pip install -e .`
    sys.path.append(str(ROOT))
from morl_interfaces.scalarization import parse_weight_pair  # noqa: E402

RESULTS = BENCH / "results" / "peers.json"
REPORT_DIR = ROOT / "results" / "peers"
WEIGHTS = ((5.0, 5.0), (2.0, 8.0), (8.0, 2.0))
ALGORITHMS = ("project", "ppo", "gpi_ls", "envelope", "eupg", "pcn")
LABELS = {"project": "project MORL-NFQ (defaults)", "ppo": "SB3 PPO (scalar H)", "gpi_ls": "GPI-LS",
          "envelope": "Envelope Q-learning", "eupg": "EUPG (harmonic)", "pcn": "PCN"}
MULTI_POLICY = {"gpi_ls", "envelope", "pcn"}
# the distributions each algorithm needs beyond the project's own
NEEDS = {"ppo": ("stable_baselines3",), "gpi_ls": ("morl_baselines", "mo_gymnasium"),
         "envelope": ("morl_baselines", "mo_gymnasium"), "eupg": ("morl_baselines", "mo_gymnasium"),
         "pcn": ("morl_baselines", "mo_gymnasium")}
DISTRIBUTIONS = ("stable-baselines3", "morl-baselines", "mo-gymnasium", "gymnasium", "torch")
EVAL_SEED = 99  # evaluate_greedy's seed in bench_learning: the same friction values for every algorithm
TRAIN_SEED = 7  # bench_learning's lockstep training seed (the project's learner)
N_STAGES = 5

# Peer settings: the libraries' defaults except where a default does not fit a 5-step episode with a
# terminal reward and a budget of 5000 steps (see docs/peers.md for the why of each).
PPO_SETTINGS = {"n_steps": 250, "batch_size": 50, "n_epochs": 10, "gamma": 1.0}
EXPLORATION_FRACTION = 0.5  # GPI-LS / Envelope: epsilon 1 -> 0.05 over this share of the budget
NET_ARCH = [256, 256]  # GPI-LS / Envelope Q-networks (library default: 4 x 256)
GPI_LS_SETTINGS = {"net_arch": NET_ARCH, "initial_epsilon": 1.0, "final_epsilon": 0.05, "gamma": 1.0,
                   "gradient_updates": 20, "learning_starts": 100, "target_net_update_freq": 200}
GPI_LS_ITERATIONS = 5  # weight-selection iterations (the budget split evenly)
GPI_LS_EVAL_EPISODES = 1  # episodes per value estimate of a corner weight (extra env steps, counted)
ENVELOPE_SETTINGS = {"net_arch": NET_ARCH, "initial_epsilon": 1.0, "final_epsilon": 0.05, "gamma": 1.0,
                     "learning_starts": 100}
EUPG_SETTINGS = {"gamma": 1.0}
PCN_SETTINGS = {"scaling_factor": [0.1, 0.1, 0.2], "gamma": 1.0}
PCN_TRAIN = {"max_return": [10.0, 10.0], "num_er_episodes": 20, "num_step_episodes": 10, "num_model_updates": 50,
             "max_buffer_size": 100}


def log(message: str) -> None:
    print(message, flush=True)


def weight_key(w: Sequence[float]) -> str:
    return f"w_{w[0]:g}_{w[1]:g}"


def missing_modules(algorithms: Sequence[str]) -> list[str]:
    needed = {"gymnasium", "torch"} | {m for a in algorithms for m in NEEDS.get(a, ())}
    return sorted(m for m in needed if importlib.util.find_spec(m) is None)


def versions() -> dict[str, str]:
    out = {}
    for name in DISTRIBUTIONS:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


# ------------------------------------------------------------------------------------ env wrappers
class Scaling:
    """The observation map of every peer: (raw - low) / (high - low) per observable, stage / 5; float32."""

    def __init__(self, process_config: Any) -> None:
        from morl_control.learning.nfq import StateNormalizer

        norm = StateNormalizer.from_process_config(process_config)
        self.low = np.append(np.asarray(norm.low, float), 0.0)
        self.span = np.append(np.asarray(norm.high, float) - np.asarray(norm.low, float), float(N_STAGES))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return ((np.asarray(obs, dtype=np.float64) - self.low) / self.span).astype(np.float32)


def make_env(seed: int, weights: Sequence[float] | None = None):
    """``morl-deep-drawing-v0`` with the scaled observation and a step counter; scalar H(R, w) if weights."""
    import gymnasium as gym

    from morl_interfaces.scalarization import harmonic_mean
    from sim_node.env import ENV_ID, register_mo_env

    register_mo_env()

    class ScaledObservation(gym.ObservationWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.scaling = Scaling(env.unwrapped.config)
            space = env.observation_space
            self.observation_space = gym.spaces.Box(self.scaling(space.low), self.scaling(space.high),
                                                    dtype=np.float32)

        def observation(self, observation):
            return self.scaling(observation)

    class StepCounter(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.steps = 0
            self.episodes = 0

        def step(self, action):
            out = self.env.step(action)
            self.steps += 1
            self.episodes += int(out[2] or out[3])
            return out

    class ScalarizedReward(gym.Wrapper):
        def __init__(self, env, w):
            super().__init__(env)
            self.w = np.asarray(w, dtype=float)

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            return obs, float(harmonic_mean(np.asarray(reward), self.w)), terminated, truncated, info

    env = gym.make(ENV_ID, disable_env_checker=True)
    env = StepCounter(ScaledObservation(env))
    counter = env
    if weights is not None:
        env = ScalarizedReward(env, weights)
    env.reset(seed=seed)  # the press's friction and noise streams; later resets continue them
    env.action_space.seed(seed)
    return env, counter


def seed_everything(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


# -------------------------------------------------------------------------------------- evaluation
def evaluate_policy(act: Callable[[int, np.ndarray], np.ndarray], weights: Sequence[float], n_episodes: int,
                    clairvoyant: float, open_loop: float) -> dict[str, Any]:
    """One policy's greedy evaluation: ``act(stage, scaled_obs (n, 5)) -> (n,) actions`` on n fresh episodes.

    The vectorized simulator and friction values of ``evaluate_greedy(seed=EVAL_SEED)`` for one learner.
    """
    from morl_interfaces.scalarization import harmonic_mean
    from sim_node.process import DeepDrawingProcess, ProcessConfig, sample_friction

    config = ProcessConfig()
    scaling = Scaling(config)
    sim = DeepDrawingProcess(config, seed=EVAL_SEED)
    friction = sample_friction(config, np.random.default_rng(EVAL_SEED), n_episodes)
    obs = sim.reset(n_episodes, friction=friction)
    info: dict = {}
    reward = np.zeros((n_episodes, 2))
    for t in range(N_STAGES):
        rows = np.concatenate([obs, np.full((n_episodes, 1), float(t))], axis=1)
        actions = np.asarray(act(t, scaling(rows)), dtype=np.int64).reshape(n_episodes)
        obs, reward, _, info = sim.step(actions)
    h = harmonic_mean(reward, np.asarray(weights, float))
    mean_h = float(h.mean())
    return {"mean_h": mean_h, "sem_h": float(h.std(ddof=1) / np.sqrt(n_episodes)),
            "fraction_of_clairvoyant": mean_h / clairvoyant, "fraction_of_open_loop": mean_h / open_loop,
            "mean_reward": reward.mean(0).tolist(),
            "failure_rate": float(np.mean(np.asarray(info.get("failed", np.zeros(n_episodes)), dtype=bool)))}


class Checked:
    """A batched greedy policy, checked against the library's own one-observation action function.

    At every stage the first ``rows`` observations also go through ``library(stage, obs)``; the share of
    equal actions is reported (``library_agreement``), so the batched form cannot drift from the library.
    """

    def __init__(self, batched: Callable[[int, np.ndarray], np.ndarray], library: Callable[[int, np.ndarray], Any],
                 rows: int = 64) -> None:
        self.batched, self.library, self.rows = batched, library, rows
        self.compared = 0
        self.agreed = 0

    def __call__(self, t: int, obs: np.ndarray) -> np.ndarray:
        actions = np.asarray(self.batched(t, obs), dtype=np.int64)
        k = min(self.rows, len(obs))
        reference = np.array([int(self.library(t, o)) for o in obs[:k]])
        self.compared += k
        self.agreed += int(np.sum(actions[:k] == reference))
        return actions


# ---------------------------------------------------------------------------------------- the peers
def train_ppo(seed: int, weights: Sequence[float], episodes: int):
    from stable_baselines3 import PPO

    env, counter = make_env(seed, weights)
    model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **PPO_SETTINGS)
    model.learn(total_timesteps=N_STAGES * episodes)
    policy = {weight_key(weights): lambda t, obs: model.predict(obs, deterministic=True)[0]}
    return policy, counter, None


def eupg_scalarization(weights: Sequence[float]):
    """H(R, w) for EUPG, which calls it with and without the weights, on numpy vectors and torch (T, 2)."""
    from morl_interfaces.scalarization import harmonic_mean

    w = np.asarray(weights, dtype=float)

    def scalarize(rewards, _weights=None):
        value = harmonic_mean(rewards, w)
        return float(value) if np.ndim(value) == 0 else value

    return scalarize


def train_eupg(seed: int, weights: Sequence[float], episodes: int):
    import torch
    from morl_baselines.common.accrued_reward_buffer import AccruedRewardReplayBuffer
    from morl_baselines.single_policy.esr.eupg import EUPG

    env, counter = make_env(seed)
    agent = EUPG(env, scalarization=eupg_scalarization(weights), weights=np.asarray(weights, float), log=False,
                 seed=seed, device="cpu", **EUPG_SETTINGS)
    # EUPG builds its episode buffer with obs_dtype=np.int32, which truncates the scaled observation to 0/1;
    # the same buffer class with float32 observations keeps it.
    agent.buffer = AccruedRewardReplayBuffer(obs_shape=agent.observation_shape, action_shape=agent.action_shape,
                                             rew_dim=agent.reward_dim, max_size=agent.buffer_size,
                                             obs_dtype=np.float32, action_dtype=np.int32)
    agent.train(total_timesteps=N_STAGES * episodes)

    @torch.no_grad()
    def act(t, obs):  # the most probable action; the accrued reward is 0 before the terminal step
        x = torch.as_tensor(obs, dtype=torch.float32)
        return agent.net(x, torch.zeros(len(x), agent.reward_dim)).argmax(1).numpy()

    return {weight_key(weights): act}, counter, None


def simplex(weights: Sequence[float]):
    """w normalized to sum 1 (the linear methods' weight simplex), as a float32 tensor."""
    import torch

    w = torch.as_tensor(np.asarray(weights, dtype=np.float32))
    return w / w.sum()


def gpi_policy(agent: Any, weights: Sequence[float]) -> Checked:
    """GPI-LS's ``eval(obs, w)`` (GPI over its weight support, dropout off) for a batch of observations."""
    import torch

    w = simplex(weights)

    @torch.no_grad()
    def batched(t, obs):
        x = torch.as_tensor(obs)
        support = torch.stack(agent.weight_support)  # (m, 2)
        n, m = len(x), len(support)
        net = agent.q_nets[0]
        net.eval()
        q = net(x.repeat(m, 1), support.repeat_interleave(n, 0)).view(m, n, agent.action_dim, agent.reward_dim)
        net.train()
        max_q, best = torch.einsum("r,mnar->mna", w, q).max(2)  # (m, n)
        return best[max_q.argmax(0), torch.arange(n)].numpy()

    return Checked(batched, lambda t, o: agent.eval(o, w.numpy()))


def envelope_policy(agent: Any, weights: Sequence[float]) -> Checked:
    """Envelope's ``eval(obs, w)`` (argmax_a w . Q(s, a, w)) for a batch of observations."""
    import torch

    w = simplex(weights)

    @torch.no_grad()
    def batched(t, obs):
        x = torch.as_tensor(obs)
        q = agent.q_net(x, w.expand(len(x), -1))
        return torch.einsum("r,nar->na", w, q).argmax(1).numpy()

    return Checked(batched, lambda t, o: agent.eval(o, w.numpy()))


def train_gpi_ls(seed: int, weights_list: Sequence[Sequence[float]], episodes: int):
    from morl_baselines.multi_policy.gpi_pd.gpi_pd import GPILS

    budget = N_STAGES * episodes
    env, counter = make_env(seed)
    eval_env, eval_counter = make_env(seed + 1000)
    settings = {**GPI_LS_SETTINGS, "epsilon_decay_steps": int(EXPLORATION_FRACTION * budget)}
    agent = GPILS(env, log=False, seed=seed, device="cpu", **settings)
    agent.train(total_timesteps=budget, eval_env=eval_env, ref_point=np.zeros(2),
                timesteps_per_iter=max(1, budget // GPI_LS_ITERATIONS), weight_selection_algo="gpi-ls",
                num_eval_episodes_for_front=GPI_LS_EVAL_EPISODES, checkpoints=False)
    return {weight_key(w): gpi_policy(agent, w) for w in weights_list}, counter, eval_counter


def train_envelope(seed: int, weights_list: Sequence[Sequence[float]], episodes: int):
    from morl_baselines.multi_policy.envelope.envelope import Envelope

    budget = N_STAGES * episodes
    env, counter = make_env(seed)
    settings = {**ENVELOPE_SETTINGS, "epsilon_decay_steps": int(EXPLORATION_FRACTION * budget),
                "homotopy_decay_steps": int(EXPLORATION_FRACTION * budget)}
    agent = Envelope(env, log=False, seed=seed, device="cpu", **settings)
    agent.train(total_timesteps=budget, weight=None)  # a random weight per episode, as in the paper
    return {weight_key(w): envelope_policy(agent, w) for w in weights_list}, counter, None


def train_pcn(seed: int, weights_list: Sequence[Sequence[float]], episodes: int):
    import torch
    from morl_baselines.common.pareto import get_non_dominated_inds
    from morl_baselines.multi_policy.pcn.pcn import PCN

    from morl_interfaces.scalarization import harmonic_mean

    env, counter = make_env(seed)
    eval_env, eval_counter = make_env(seed + 1000)
    agent = PCN(env, scaling_factor=np.asarray(PCN_SETTINGS["scaling_factor"], np.float32), log=False, seed=seed,
                device="cpu", gamma=PCN_SETTINGS["gamma"])
    # PCN saves its model and evaluates up to num_points_pf episodes at every checkpoint (each iteration at
    # this budget); both only feed its wandb logging, so they are skipped: no files, no extra episodes.
    agent.save = lambda *args, **kwargs: None
    agent.evaluate = lambda *args, **kwargs: ([], None, None)
    train = {**PCN_TRAIN, "max_return": np.asarray(PCN_TRAIN["max_return"], np.float32)}
    agent.train(total_timesteps=N_STAGES * episodes, eval_env=eval_env, ref_point=np.zeros(2), **train)
    # the command at weight w: PCN's stored non-dominated return with the largest H(return, w), horizon 5
    returns = np.array([e[2][0].reward for e in agent.experience_replay], dtype=np.float32)
    front = returns[np.asarray(get_non_dominated_inds(returns), dtype=bool)]
    policies, commands = {}, {}
    for w in weights_list:
        command = front[int(np.argmax(harmonic_mean(front, np.asarray(w, float))))]
        commands[weight_key(w)] = command.tolist()

        @torch.no_grad()
        def batched(t, obs, command=command):
            n = len(obs)
            log_probs = agent.model(torch.as_tensor(obs), torch.as_tensor(command).expand(n, -1),
                                    torch.full((n, 1), float(N_STAGES - t)))
            return log_probs.argmax(1).numpy()

        def library(t, o, command=command):
            agent.set_desired_return_and_horizon(command, np.float32(N_STAGES - t))
            return agent.eval(o)

        policies[weight_key(w)] = Checked(batched, library)
    return policies, counter, {"commands": commands, "front_size": len(front), "eval_counter": eval_counter}


TRAINERS = {"ppo": train_ppo, "eupg": train_eupg, "gpi_ls": train_gpi_ls, "envelope": train_envelope,
            "pcn": train_pcn}
SETTINGS = {
    "ppo": {"library": "stable-baselines3", "class": "PPO('MlpPolicy')", **PPO_SETTINGS,
            "reward": "H(R, w) at the terminal step, 0 before"},
    "gpi_ls": {"library": "morl-baselines", "class": "GPILS", **GPI_LS_SETTINGS,
               "epsilon_decay_share_of_budget": EXPLORATION_FRACTION, "weight_selection_algo": "gpi-ls",
               "iterations": GPI_LS_ITERATIONS, "num_eval_episodes_for_front": GPI_LS_EVAL_EPISODES,
               "utility": "linear w . Q (w normalized to sum 1)"},
    "envelope": {"library": "morl-baselines", "class": "Envelope", **ENVELOPE_SETTINGS,
                 "epsilon_and_homotopy_decay_share_of_budget": EXPLORATION_FRACTION,
                 "training_weights": "a random weight per episode", "utility": "linear w . Q (w normalized)"},
    "eupg": {"library": "morl-baselines", "class": "EUPG", **EUPG_SETTINGS, "scalarization": "H(R, w)",
             "buffer": "AccruedRewardReplayBuffer with float32 observations (EUPG's own is int32)",
             "greedy": "argmax of the policy's action probabilities"},
    "pcn": {"library": "morl-baselines", "class": "PCN", **PCN_SETTINGS, **PCN_TRAIN,
            "command": "the stored non-dominated return with the largest H(return, w), horizon 5"},
    "project": {"library": "morl_control", "class": "BatchedMorlNfq(LearnerConfig())",
                "training": "bench_learning.train_lockstep (seeds x weights in lockstep)",
                "evaluation": "morl_control.learning.evaluation.evaluate_greedy"},
}


def summarize_runs(per_seed: list[dict[str, Any]], rng: np.random.Generator) -> dict[str, Any]:
    from bench_learning import summarize

    fractions = np.array([r["fraction_of_clairvoyant"] for r in per_seed])
    return {"fraction_of_clairvoyant": summarize(fractions, rng),
            "fraction_of_open_loop": summarize(np.array([r["fraction_of_open_loop"] for r in per_seed]), rng),
            "mean_h_per_seed": [round(r["mean_h"], 5) for r in per_seed],
            "failure_rate_mean": float(np.mean([r["failure_rate"] for r in per_seed])),
            "mean_reward": np.mean([r["mean_reward"] for r in per_seed], axis=0).tolist()}


def run_peer(name: str, seeds: Sequence[int], weights_list: Sequence[Sequence[float]], episodes: int,
             eval_episodes: int, oracle: dict[str, dict], rng: np.random.Generator) -> dict[str, Any]:
    multi = name in MULTI_POLICY
    per_weight: dict[str, list] = {weight_key(w): [] for w in weights_list}
    runs = []
    for seed in seeds:
        for target in ([None] if multi else list(weights_list)):
            seed_everything(seed)
            t0 = time.perf_counter()
            trained = TRAINERS[name](seed, weights_list if multi else target, episodes)
            policies, counter, extra = trained
            train_s = time.perf_counter() - t0
            run: dict[str, Any] = {"seed": seed, "trained_for": "all weights" if multi else list(target),
                                   "env_steps": counter.steps, "env_episodes": counter.episodes,
                                   "train_s": round(train_s, 1)}
            if name == "gpi_ls":
                run["extra_eval_env_steps"] = extra.steps
            elif extra is not None:
                run.update({k: v for k, v in extra.items() if k != "eval_counter"})
                if "eval_counter" in extra:
                    run["extra_eval_env_steps"] = extra["eval_counter"].steps
            t0 = time.perf_counter()
            for key, act in policies.items():
                w = next(w for w in weights_list if weight_key(w) == key)
                result = evaluate_policy(act, w, eval_episodes, oracle[key]["clairvoyant"], oracle[key]["open_loop"])
                if isinstance(act, Checked):
                    result["library_agreement"] = act.agreed / max(1, act.compared)
                per_weight[key].append({"seed": seed, **result})
                log(f"  {name} seed {seed} {key}: {result['fraction_of_clairvoyant']:.3f} of clairvoyant "
                    f"(train {train_s:.0f} s, {counter.steps} steps)")
            run["eval_s"] = round(time.perf_counter() - t0, 1)
            runs.append(run)
    return {"label": LABELS[name], "multi_policy": multi,
            "trained": "once per seed, evaluated at each weight" if multi else "one run per seed and weight",
            "settings": SETTINGS[name], "runs": runs,
            "results": {key: {**summarize_runs(rows, rng), "per_seed": rows} for key, rows in per_weight.items()}}


def run_project(seeds: Sequence[int], weights_list: Sequence[Sequence[float]], episodes: int, eval_episodes: int,
                oracle: dict[str, dict], rng: np.random.Generator) -> dict[str, Any]:
    from bench_learning import Group, process_for, train_lockstep

    from morl_control.learning.evaluation import evaluate_greedy
    from morl_control.learning.nfq import BatchedMorlNfq, LearnerConfig, StateNormalizer

    process = process_for("beta_3_15")  # the default process, as the env's
    weights = np.repeat(np.asarray(weights_list, dtype=float), len(seeds), axis=0)  # weight-major
    learner = BatchedMorlNfq(LearnerConfig(), len(weights), weights, seed=list(seeds) * len(weights_list),
                             normalizer=StateNormalizer.from_process_config(process))
    t0 = time.perf_counter()
    fit_s = train_lockstep([Group("default", "beta_3_15", process, learner, weights)], episodes, TRAIN_SEED, log)
    train_s = time.perf_counter() - t0
    clairvoyant = np.array([oracle[weight_key(w)]["clairvoyant"] for w in weights])
    t0 = time.perf_counter()
    ev = evaluate_greedy(learner, eval_episodes, process_config=process, seed=EVAL_SEED, oracle=clairvoyant)
    eval_s = time.perf_counter() - t0
    results = {}
    for i, w in enumerate(weights_list):
        key = weight_key(w)
        rows = []
        for j, seed in enumerate(seeds):
            k = i * len(seeds) + j
            rows.append({"seed": seed, "mean_h": float(ev.mean_h[k]), "sem_h": float(ev.sem_h[k]),
                         "fraction_of_clairvoyant": float(ev.oracle_fraction[k]),
                         "fraction_of_open_loop": float(ev.mean_h[k] / oracle[key]["open_loop"]),
                         "mean_reward": ev.mean_reward[k].tolist(), "failure_rate": float(ev.failure_rate[k])})
            log(f"  project seed {seed} {key}: {rows[-1]['fraction_of_clairvoyant']:.3f} of clairvoyant")
        results[key] = {**summarize_runs(rows, rng), "per_seed": rows}
    return {"label": LABELS["project"], "multi_policy": False,
            "trained": "one learner per seed and weight, in lockstep",
            "settings": {**SETTINGS["project"], "config": LearnerConfig().to_dict()},
            "runs": [{"seeds": list(seeds), "learners": len(weights), "env_steps_per_learner": N_STAGES * episodes,
                      "train_s": round(train_s, 1), "fit_s": fit_s, "eval_s": round(eval_s, 1)}],
            "results": results}


def process_mapping() -> dict[str, Any]:
    """The process every algorithm trains and is judged on (the env's: the default), as a JSON mapping."""
    from sim_node.process import ProcessConfig

    return json.loads(json.dumps(ProcessConfig().to_dict()))


def oracle_for(weights_list: Sequence[Sequence[float]]) -> dict[str, dict]:
    from sim_node import solution_space
    from sim_node.process import ProcessConfig

    space = solution_space.enumerate_solution_space(ProcessConfig())
    table = solution_space.oracle_table(space, [tuple(w) for w in weights_list], feedback_samples=4000)
    return {weight_key((row["w_infeed"], row["w_thickness"])): {
        "clairvoyant": row["clairvoyant"], "open_loop": row["open_loop"],
        "open_loop_schedule": row["open_loop_schedule"], "bayes_feedback": row["feedback_after_stage2"]}
        for row in table["rows"]}


# ----------------------------------------------------------------------------------------- reports
def table_markdown(results: dict[str, Any]) -> str:
    keys = [weight_key(w) for w in results["weights"]]
    head = " | ".join(f"w = ({w[0]:g}, {w[1]:g})" for w in results["weights"])
    machine = results.get("machine", {})
    lines = [
        "# Peers: fraction of the clairvoyant oracle",
        "",
        f"Greedy H(R, w) on {results['eval_episodes']} fresh episodes per seed, as a fraction of the clairvoyant "
        f"oracle at that weight: mean / worst (per seed). {results['episodes']} training episodes "
        f"({N_STAGES * results['episodes']} env steps) per run, seeds {results['seeds']}. "
        f"Process: {results.get('process_config', 'not recorded')}. "
        f"Machine: {machine.get('cpu_model', '?')}, {machine.get('usable_cpus', '?')} usable CPUs.",
        "",
        f"| algorithm | trained | {head} |",
        "| --- | --- |" + " --- |" * len(keys),
    ]
    for entry in results["algorithms"].values():
        cells = []
        for key in keys:
            f = entry["results"].get(key, {}).get("fraction_of_clairvoyant")
            if f is None:
                cells.append("-")
                continue
            cells.append(f"{f['mean']:.3f} / {f['worst']:.3f} ({', '.join(f'{v:.3f}' for v in f['per_seed'])})")
        trained = "once per seed" if entry["multi_policy"] else "per seed and weight"
        lines.append(f"| {entry['label']} | {trained} | " + " | ".join(cells) + " |")
    oracle = results["oracle"]
    lines.append("| reference: best open-loop schedule | - | "
                 + " | ".join(f"{oracle[k]['open_loop'] / oracle[k]['clairvoyant']:.3f}" for k in keys) + " |")
    lines.append("| reference: Bayes feedback after stage 2 | - | "
                 + " | ".join(f"{oracle[k]['bayes_feedback'] / oracle[k]['clairvoyant']:.3f}" for k in keys) + " |")
    lines += ["", "Clairvoyant oracle E_mu[max H]: "
              + ", ".join(f"({w[0]:g}, {w[1]:g}) {oracle[weight_key(w)]['clairvoyant']:.3f}"
                          for w in results["weights"]) + "."]
    if results.get("note"):
        lines.append(f"Run: {results['note']}")
    gpi = results["algorithms"].get("gpi_ls")
    if gpi:
        extra = [r.get("extra_eval_env_steps", 0) for r in gpi["runs"]]
        lines.append(f"GPI-LS also ran {min(extra)}-{max(extra)} env steps per seed in its own weight-selection "
                     "evaluations, beyond the training budget.")
    return "\n".join(lines) + "\n"


def figure(results: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["algorithms"])
    weights = results["weights"]
    fig, ax = plt.subplots(figsize=(10.0, 4.5))
    width = 0.8 / max(1, len(names))
    colors = plt.get_cmap("tab10")
    for i, name in enumerate(names):
        entry = results["algorithms"][name]
        for j, w in enumerate(weights):
            f = entry["results"].get(weight_key(w), {}).get("fraction_of_clairvoyant")
            if f is None:
                continue
            x = j + (i - (len(names) - 1) / 2) * width
            ax.bar(x, f["mean"], width * 0.9, color=colors(i % 10), alpha=0.6, label=entry["label"] if j == 0 else None)
            ax.scatter([x] * len(f["per_seed"]), f["per_seed"], s=12, color="k", zorder=3)
    for j, w in enumerate(weights):
        o = results["oracle"][weight_key(w)]
        ax.hlines(o["open_loop"] / o["clairvoyant"], j - 0.45, j + 0.45, colors="0.3", linestyles="--",
                  label="best open-loop schedule" if j == 0 else None)
    ax.set_xticks(range(len(weights)), [f"w = ({w[0]:g}, {w[1]:g})" for w in weights])
    ax.set_ylabel("greedy H / clairvoyant oracle")
    low = min(min(e["results"][k]["fraction_of_clairvoyant"]["worst"] for k in e["results"])
              for e in results["algorithms"].values())
    ax.set_ylim(max(0.0, min(0.8, low - 0.05)), 1.01)
    ax.set_title(f"Peers on {results['env']}: {results['episodes']} training episodes per run; "
                 f"bars: mean over seeds {results['seeds']}, dots: seeds", fontsize=10)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_reports(results: dict[str, Any], report_dir: Path) -> None:
    report_dir.mkdir(parents=True, exist_ok=True)
    (report_dir / "table.md").write_text(table_markdown(results))
    if results["algorithms"]:
        figure(results, report_dir / "figure.png")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="seeds per algorithm and weight")
    parser.add_argument("--first-seed", type=int, default=100, help="seeds first-seed, first-seed + 1, ...")
    parser.add_argument("--episodes", type=int, default=1000, help="training episodes per run (5 env steps each)")
    parser.add_argument("--eval-episodes", type=int, default=2000, help="fresh greedy episodes per seed and weight")
    parser.add_argument("--weights", type=parse_weight_pair, nargs="+", default=list(WEIGHTS),
                        help="w_infeed,w_thickness ...")
    parser.add_argument("--algorithms", nargs="+", choices=ALGORITHMS, default=list(ALGORITHMS))
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--report-dir", type=Path, default=REPORT_DIR, help="table.md and figure.png")
    parser.add_argument("--report-only", action="store_true", help="rewrite the table and figure from --out")
    parser.add_argument("--note", default="", help="a line on how this run was made, kept in the JSON and the table")
    parser.add_argument("--merge", action="store_true",
                        help="keep the other algorithms and seeds already in --out (same episodes, weights, "
                             "evaluation and process); a seed run again replaces its rows")
    args = parser.parse_args(argv)
    if args.report_only:
        if not args.out.exists():
            print(f"bench_peers: {args.out} does not exist; run the benchmark first", file=sys.stderr)
            return 2
        write_reports(json.loads(args.out.read_text()), args.report_dir)
        log(f"wrote {args.report_dir}/table.md and figure.png")
        return 0
    if args.seeds < 1 or args.episodes < 1 or args.eval_episodes < 2:
        print("bench_peers: --seeds and --episodes must be >= 1, --eval-episodes >= 2", file=sys.stderr)
        return 2
    missing = missing_modules(args.algorithms)
    if missing:
        print(f"bench_peers: the peers libraries are missing ({', '.join(missing)}); install the extra: "
              "pip install -e .[peers]", file=sys.stderr)
        return 2
    os.environ.setdefault("WANDB_MODE", "disabled")  # morl-baselines imports wandb; nothing is logged
    import torch

    torch.set_num_threads(1)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    weights_list = [tuple(float(x) for x in w) for w in args.weights]
    start = time.perf_counter()
    oracle = oracle_for(weights_list)
    results: dict[str, Any] = {
        "env": "morl-deep-drawing-v0", "episodes": args.episodes, "env_steps_per_run": N_STAGES * args.episodes,
        "eval_episodes": args.eval_episodes, "eval_seed": EVAL_SEED, "seeds": seeds,
        "weights": [list(w) for w in weights_list],
        "observation": "env observation scaled: (x - low) / (high - low) by the process config's observation "
                       "ranges (BHF over 0..140 kN), stage / 5; float32",
        "fraction_of": "the clairvoyant oracle E_mu[max_schedule H(R, w)] (sim_node.solution_space.oracle_table)",
        "defaults": {"seeds": 3, "episodes": 1000, "eval_episodes": 2000, "weights": [list(w) for w in WEIGHTS]},
        "versions": versions(), "oracle": oracle, "algorithms": {},
        "process_config": "default (config/process.yaml)", "process": process_mapping(),
    }
    if args.note:
        results["note"] = args.note
    if args.merge and args.out.exists() and not same_budget(json.loads(args.out.read_text()), results):
        print(f"bench_peers: --merge: {args.out} has other {', '.join(BUDGET_KEYS)}", file=sys.stderr)
        return 2
    rng = np.random.default_rng(0)
    own: dict[str, Any] = {}
    for name in args.algorithms:
        log(f"{name}: {len(seeds)} seed(s), {args.episodes} episodes per run")
        t0 = time.perf_counter()
        if name == "project":
            entry = run_project(seeds, weights_list, args.episodes, args.eval_episodes, oracle, rng)
        else:
            entry = run_peer(name, seeds, weights_list, args.episodes, args.eval_episodes, oracle, rng)
        entry["wall_s"] = round(time.perf_counter() - t0, 1)
        own[name] = entry
        results = write_results(args.out, results, own, args.merge)  # after each algorithm: partial results
        log(f"{name}: done in {entry['wall_s']:.0f} s; "
            + ", ".join(f"{k} {v['fraction_of_clairvoyant']['mean']:.3f}" for k, v in entry["results"].items()))
    write_reports(results, args.report_dir)
    log(f"wrote {args.out}, {args.report_dir}/table.md, figure.png ({time.perf_counter() - start:.0f} s; "
        f"all algorithms {results['wall_s']:.0f} s)")
    return 0


BUDGET_KEYS = ("episodes", "eval_episodes", "weights", "process")


def same_budget(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return all(a.get(k) == b.get(k) for k in BUDGET_KEYS)


def run_seeds(run: dict[str, Any]) -> set[int]:
    return set(run["seeds"]) if "seeds" in run else {run["seed"]}


def entry_seeds(entry: dict[str, Any]) -> set[int]:
    return set().union(*(run_seeds(r) for r in entry["runs"]))


def merge_entry(previous: dict[str, Any], own: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """One algorithm's seeds from two runs: this run's seeds replace the same seeds of ``previous``; the
    summaries are recomputed over all. Another configuration of the algorithm (``settings``) replaces
    ``previous`` whole."""
    if previous.get("settings") != own.get("settings"):
        return own
    mine = entry_seeds(own)
    runs = [r for r in previous["runs"] if not run_seeds(r) & mine] + own["runs"]
    results = {}
    for key in dict.fromkeys([*previous["results"], *own["results"]]):
        rows = {r["seed"]: r for r in previous["results"].get(key, {}).get("per_seed", [])}
        rows.update({r["seed"]: r for r in own["results"].get(key, {}).get("per_seed", [])})
        merged = [rows[seed] for seed in sorted(rows)]
        results[key] = {**summarize_runs(merged, rng), "per_seed": merged}
    parts = [part for part in wall_parts(previous) if not set(part["seeds"]) & mine] + wall_parts(own)
    return {**own, "runs": runs, "results": results, "wall_s_parts": parts,
            "wall_s": round(sum(part["wall_s"] for part in parts), 1)}


def wall_parts(entry: dict[str, Any]) -> list[dict[str, Any]]:
    """The wall time of each run an entry was merged from, with the seeds it ran."""
    return entry.get("wall_s_parts") or [{"seeds": sorted(entry_seeds(entry)), "wall_s": entry.get("wall_s", 0.0)}]


def write_results(path: Path, results: dict[str, Any], own: dict[str, Any], merge: bool) -> dict[str, Any]:
    """Write this run's algorithms; with ``merge``, also those another run left in ``path`` (read just now,
    so two runs with disjoint ``--algorithms`` or ``--seeds`` can share one file; ``merge_entry``)."""
    from machine import with_machine

    algorithms = dict(own)
    if merge and path.exists():
        previous = json.loads(path.read_text())
        if same_budget(previous, results):
            rng = np.random.default_rng(0)
            for name, entry in previous.get("algorithms", {}).items():
                algorithms[name] = merge_entry(entry, own[name], rng) if name in own else entry
    out = {**results, "algorithms": {a: algorithms[a] for a in ALGORITHMS if a in algorithms}}
    out["seeds"] = sorted(set().union(*(entry_seeds(e) for e in out["algorithms"].values())))
    out["algorithms_missing"] = [a for a in ALGORITHMS if a not in algorithms]
    out["wall_s"] = round(sum(e["wall_s"] for e in out["algorithms"].values()), 1)  # the algorithms' sum
    out = with_machine(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    raise SystemExit(main())
