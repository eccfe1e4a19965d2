"""Retraining in a worker process gives exactly what the thread path gives, survives a crash, and
leaves no process behind."""
from __future__ import annotations

import os
import signal

import numpy as np
import pytest
import torch

from morl_control.learning.nfq import LearnerConfig, MorlNfq, fit_snapshot
from morl_control.learning.retrain_worker import RetrainWorker, RetrainWorkerError

SMALL = {"retrain_every": 4, "hidden_layers": [[4], [4], [4], [4], [4]], "lbfgs": {"max_iter": 20}}


def small_config() -> LearnerConfig:
    return LearnerConfig.from_dict(SMALL)


def feed(learner: MorlNfq, episodes: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        obs = rng.uniform(np.asarray(learner.normalizer.low), np.asarray(learner.normalizer.high), size=(6, 4))
        learner.record_episode(obs, rng.integers(0, 7, size=5), rng.uniform(-1.0, 0.0, size=2))


def greedy(learner: MorlNfq, seed: int = 5) -> list[int]:
    rng = np.random.default_rng(seed)
    rows = rng.uniform(learner.normalizer.low, learner.normalizer.high, size=(20, 4))
    return [learner.greedy_action(stage, row) for stage in range(5) for row in rows]


def assert_same_models(a: MorlNfq, b: MorlNfq) -> None:
    for ta, tb in zip(a.models.thetas, b.models.thetas, strict=True):
        assert torch.equal(ta, tb)
    np.testing.assert_array_equal(a.models.fit_loss, b.models.fit_loss)
    for ra, rb in zip(a.train_rngs, b.train_rngs, strict=True):
        assert ra.bit_generator.state == rb.bit_generator.state


@pytest.fixture
def worker():
    w = RetrainWorker()
    yield w
    w.close()
    assert not w.alive


def test_worker_process_retrain_equals_thread_retrain_over_two_retrains(worker):
    threaded, remote = MorlNfq(small_config(), seed=3), MorlNfq(small_config(), seed=3)
    for round_ in range(2):  # the second fit starts from the first one's models and random streams
        feed(threaded, 6, seed=round_)
        feed(remote, 6, seed=round_)
        threaded.retrain()
        worker.submit(remote.retrain_snapshot())
        result = worker.poll(timeout_s=60)
        assert result is not None
        remote.install_models(result.models, train_rng_states=result.train_rng_states)
        assert_same_models(threaded, remote)
        assert greedy(threaded) == greedy(remote)
    # Acting afterwards draws the same exploration.
    obs = 0.5 * (np.asarray(threaded.normalizer.high) + np.asarray(threaded.normalizer.low))
    assert [threaded.act(0, obs).action for _ in range(30)] == [remote.act(0, obs).action for _ in range(30)]


def test_snapshot_does_not_touch_the_learner_until_installed():
    learner = MorlNfq(small_config(), seed=1)
    feed(learner, 6, seed=0)
    before = [r.bit_generator.state for r in learner.train_rngs]
    result = fit_snapshot(learner.retrain_snapshot())
    assert [r.bit_generator.state for r in learner.train_rngs] == before
    assert not learner.models.trained.any()
    assert result.train_rng_states != before
    learner.install_models(result.models, train_rng_states=result.train_rng_states)
    assert learner.models.trained.all()


def test_checkpoint_round_trip_after_a_worker_retrain_continues_identically(worker, tmp_path):
    reference, remote = MorlNfq(small_config(), seed=2), MorlNfq(small_config(), seed=2)
    feed(reference, 6, seed=0)
    feed(remote, 6, seed=0)
    reference.retrain()
    worker.submit(remote.retrain_snapshot())
    result = worker.poll(timeout_s=60)
    remote.install_models(result.models, train_rng_states=result.train_rng_states)
    remote.save(tmp_path / "ckpt.pt")
    resumed = MorlNfq.load(tmp_path / "ckpt.pt")
    feed(reference, 4, seed=9)
    feed(resumed, 4, seed=9)
    reference.retrain()
    resumed.retrain()
    assert_same_models(reference, resumed)


def test_worker_crash_is_reported_and_the_worker_restarts(worker):
    learner = MorlNfq(small_config(), seed=0)
    feed(learner, 6, seed=0)
    worker.submit(learner.retrain_snapshot())
    os.kill(worker.pid, signal.SIGKILL)
    with pytest.raises(RetrainWorkerError, match="died"):
        worker.poll(timeout_s=30)
    assert worker.alive and worker.restarts == 1 and not worker.busy
    worker.submit(learner.retrain_snapshot())  # the fresh worker fits the next one
    assert worker.poll(timeout_s=60) is not None


def test_a_failing_fit_is_reported_and_the_worker_stays_up(worker):
    learner = MorlNfq(small_config(), seed=0)
    feed(learner, 6, seed=0)
    snapshot = learner.retrain_snapshot()
    snapshot.observations = snapshot.observations[:, :, :2]  # corrupt: wrong number of stages
    pid = worker.pid
    worker.submit(snapshot)
    with pytest.raises(RetrainWorkerError, match="retrain failed in the worker"):
        worker.poll(timeout_s=60)
    assert worker.pid == pid and worker.alive


def test_fork_is_refused():
    with pytest.raises(ValueError, match="fork"):
        RetrainWorker(start_method="fork")
