"""Small fixed-horizon MDPs with terminal vector rewards and known optimal policies (test helpers)."""
from __future__ import annotations

import numpy as np

from morl_control.learning.nfq import BatchedMorlNfq, StateNormalizer

N_STAGES = 5
# raw rows: (context or running action sum, stage index, distance so far, applied BHF in kN)
NORMALIZER = StateNormalizer(low=(0.0, 0.0, 0.0, 0.0), high=(30.0, 5.0, 20.0, 140.0))


class MatchingMdp:
    """A hidden context c in {0, 1}, revealed from observation 1 on; optimal a_0 = 3, a_t = 1 + 4c.

    Both objectives lose with the distance to the optimal schedule, so the optimal policy is the same
    for every weight and both update modes must find it. Optimal H = 10.
    """

    optimal_value = 10.0

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def targets(self, context: np.ndarray) -> np.ndarray:
        out = np.repeat((1 + 4 * context)[:, None], N_STAGES, axis=1)
        out[:, 0] = 3
        return out

    def run(self, policy, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Episodes under ``policy(stage, rows (n, 4)) -> actions (n,)``: observations, actions, rewards."""
        context = self.rng.integers(0, 2, size=n)
        obs = np.zeros((n, N_STAGES + 1, 4))
        obs[:, 0, 3] = 10.0
        actions = np.zeros((n, N_STAGES), dtype=np.int64)
        targets = self.targets(context)
        for t in range(N_STAGES):
            actions[:, t] = policy(t, obs[:, t])
            so_far = np.abs(actions[:, :t + 1] - targets[:, :t + 1]).sum(1)
            obs[:, t + 1] = np.stack([10.0 + 10.0 * context + self.rng.normal(0, 0.3, n), np.full(n, t + 1.0),
                                      so_far, (actions[:, t] + 1) * 20.0], axis=1)
        distance = np.abs(actions - targets).sum(1)
        rewards = np.stack([10.0 - 0.4 * distance, 10.0 - 0.05 * distance ** 2], axis=1).clip(0.0, None)
        return obs, actions, rewards


class ConflictMdp:
    """Objectives in conflict through the mean action u in [0, 1]: R = 10 (u, 1 - u) + noise.

    The state carries the running action sum, so the optimum (u = 0.5 for equal weights) is reachable
    in many ways; component-wise maxima over a' overestimate both objectives.
    """

    def __init__(self, seed: int, noise: float = 0.0):
        self.rng = np.random.default_rng(seed)
        self.noise = noise

    def run(self, policy, n: int):
        obs = np.zeros((n, N_STAGES + 1, 4))
        obs[:, 0, 3] = 10.0
        actions = np.zeros((n, N_STAGES), dtype=np.int64)
        for t in range(N_STAGES):
            actions[:, t] = policy(t, obs[:, t])
            obs[:, t + 1] = np.stack([actions[:, :t + 1].sum(1), np.full(n, t + 1.0), np.zeros(n),
                                      (actions[:, t] + 1) * 20.0], axis=1)
        u = actions.sum(1) / (6.0 * N_STAGES)
        rewards = 10.0 * np.stack([u, 1.0 - u], axis=1) + self.rng.normal(0, self.noise, (n, 2))
        return obs, actions, rewards.clip(0.0, 10.0)


def run_learner(learner: BatchedMorlNfq, mdp, n_episodes: int, record_q: bool = False):
    """Act-learn loop for a K = 1 learner; returns rewards (n, 2) and decision-time Q of taken actions (n, 5, out)."""
    rewards, q_taken = [], []
    for _ in range(n_episodes):
        qs = []

        def policy(stage, rows, qs=qs):  # this episode's list
            decision = BatchedMorlNfq.act(learner, stage, rows)  # batch API also on a MorlNfq
            qs.append(decision.q_vectors[0])
            return decision.actions

        obs, actions, reward = mdp.run(policy, 1)
        if learner.record_episodes(obs, actions, reward):
            learner.retrain()
        rewards.append(reward[0])
        q_taken.append(np.stack(qs))
    return np.asarray(rewards), np.asarray(q_taken)
