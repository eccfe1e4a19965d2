"""Learner checkpoints: one file, safe to load, versioned.

The file is ``torch.save`` of a flat dict of tensors plus one JSON string of metadata (config, seeds,
weights, counters, normalizer, random generator states), one JSON string of caller data (``extra``: the
agent keeps its log lineage there) and a SHA-256 digest over all of it. It is read with
``weights_only=True``, so no pickled code is ever executed; anything that is not our format, of another
version, or whose content does not match its digest (tampered, bit rot) raises CheckpointError.

Writes are atomic: the bytes go to a temporary file in the same folder, are fsynced, and replace the old
checkpoint by one rename, so a crash or a full disk leaves the previous checkpoint intact; a write the
system refuses raises CheckpointWriteError in words (``no space left on device``).
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT_NAME = "morl_nfq_checkpoint"
FORMAT_VERSION = 2  # 2: content digest and caller extra data


class CheckpointError(ValueError):
    """A checkpoint file that is missing, corrupt, foreign, or of an unsupported version."""


class CheckpointWriteError(CheckpointError):
    """The system refused to write a checkpoint (a full disk, an I/O error, no permission); ``path`` and
    ``errno`` say where and why, the message says it in words. The previous checkpoint is intact."""

    def __init__(self, path: str | Path, exc: OSError) -> None:
        words = os.strerror(exc.errno) if exc.errno else (exc.strerror or str(exc) or type(exc).__name__)
        super().__init__(f"cannot write checkpoint {path}: {words[:1].lower() + words[1:]}")
        self.path = str(path)
        self.errno = exc.errno


def payload_digest(payload: dict[str, Any]) -> str:
    """SHA-256 over every entry but ``digest`` (keys sorted; tensors by dtype, shape and bytes)."""
    h = hashlib.sha256()
    for key in sorted(k for k in payload if k != "digest"):
        value = payload[key]
        h.update(key.encode() + b"\0")
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        else:
            h.update(repr(value).encode())
        h.update(b"\0")
    return h.hexdigest()


def save_learner(learner, path: str | Path, extra: dict[str, Any] | None = None) -> None:
    """Write ``learner`` (a BatchedMorlNfq) to ``path`` atomically (temp file + fsync + rename).

    ``extra`` is a JSON-serializable dict stored beside the learner (read back by :func:`load_checkpoint`).
    Raises CheckpointWriteError when the file cannot be written; no temporary file is left behind.
    """
    path = Path(path)
    extra_json = json.dumps(extra or {})
    with learner._lock:
        n = int(learner._count.max())
        models = learner.models
        meta = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "class": type(learner).__name__,
            "config": learner.config.to_dict(),
            "n_learners": learner.n_learners,
            "seeds": [int(s) for s in learner.seeds],
            "weights": learner.weights.tolist(),
            "episodes": learner._episodes.tolist(),
            "task_episodes": learner._task_episodes.tolist(),
            "task_index": learner._task_index.tolist(),
            "counts": learner._count.tolist(),
            "normalizer": {"low": list(learner.normalizer.low), "high": list(learner.normalizer.high)},
            "act_rngs": [rng.bit_generator.state for rng in learner.act_rngs],
            "train_rngs": [rng.bit_generator.state for rng in learner.train_rngs],
            "models_trained": models.trained.tolist(),
            "models_episodes_used": models.episodes_used.tolist(),
        }
        payload: dict[str, Any] = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "metadata_json": json.dumps(meta),
            "extra_json": extra_json,
            "observations": torch.from_numpy(learner._observations[:, :n].copy()),
            "actions": torch.from_numpy(learner._actions[:, :n].copy()),
            "rewards": torch.from_numpy(learner._rewards[:, :n].copy()),
            "fit_loss": torch.from_numpy(np.asarray(models.fit_loss, dtype=np.float64)),
            "fit_iterations": torch.from_numpy(np.asarray(models.fit_iterations, dtype=np.int64)),
        }
        for t, theta in enumerate(models.thetas):
            payload[f"theta_{t}"] = theta.detach().clone()
    payload["digest"] = payload_digest(payload)
    buffer = io.BytesIO()  # torch's own file errors do not say which (``basic_ios::clear``): write the bytes here
    torch.save(payload, buffer)
    write_atomically(path, buffer.getbuffer())


def write_atomically(path: str | Path, data: bytes | memoryview) -> None:
    """``data`` as the new content of ``path``: temp file beside it, fsync, rename, fsync of the folder.
    Raises CheckpointWriteError (the temp file removed, an existing ``path`` untouched)."""
    path = Path(path)
    tmp: str | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise CheckpointWriteError(path, exc) from None
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
    try:  # the rename itself on disk; a folder that cannot be opened or synced only loses that guarantee
        folder = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)
    except OSError:
        pass


def _require(condition: bool, path: Path, what: str) -> None:
    if not condition:
        raise CheckpointError(f"{path}: {what}")


def load_learner(path: str | Path, as_class: type | None = None):
    """Rebuild the learner saved at ``path``; it continues exactly as the saved one would have.

    ``as_class`` (MorlNfq or BatchedMorlNfq) overrides the saved class; MorlNfq needs K = 1.
    """
    return load_checkpoint(path, as_class)[0]


def load_checkpoint(path: str | Path, as_class: type | None = None) -> tuple[Any, dict[str, Any]]:
    """``(learner, extra)`` of the checkpoint at ``path`` (see :func:`load_learner`, :func:`save_learner`)."""
    from morl_control.learning.nfq import (
        N_OBJECTIVES,
        N_OBSERVATIONS,
        N_STAGES,
        BatchedMorlNfq,
        LearnerConfig,
        MorlNfq,
        StageModels,
        StateNormalizer,
    )

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt / foreign / pickled files
        raise CheckpointError(f"{path}: not a readable learner checkpoint ({type(exc).__name__}: {exc})") from None
    _require(isinstance(payload, dict) and payload.get("format") == FORMAT_NAME, path,
             f"not a {FORMAT_NAME} file")
    _require(payload.get("version") == FORMAT_VERSION, path,
             f"checkpoint version {payload.get('version')!r} is not supported (expected {FORMAT_VERSION})")
    try:
        meta = json.loads(payload["metadata_json"])
        # a checkpoint config without these keys belongs to a learner fed the BHF, with no caution
        config = LearnerConfig.from_dict({"action_input": "bhf", "pessimism": 0.0, **meta["config"]})
        k = int(meta["n_learners"])
        cls: type[Any] = as_class or (MorlNfq if meta["class"] == "MorlNfq" else BatchedMorlNfq)
        normalizer = StateNormalizer(tuple(meta["normalizer"]["low"]), tuple(meta["normalizer"]["high"]))
        if issubclass(cls, MorlNfq):
            _require(k == 1, path, "a MorlNfq checkpoint must hold one learner")
            learner = cls(config, meta["weights"][0], meta["seeds"][0], normalizer)
        else:
            learner = cls(config, k, meta["weights"], meta["seeds"], normalizer)
        counts = np.asarray(meta["counts"], dtype=np.int64)
        obs = payload["observations"].numpy()
        act = payload["actions"].numpy()
        rew = payload["rewards"].numpy()
        n = int(counts.max()) if counts.size else 0
        _require(counts.shape == (k,) and bool(np.all(counts >= 0)), path, "bad sample counts")
        _require(obs.shape == (k, n, N_STAGES + 1, N_OBSERVATIONS) and act.shape == (k, n, N_STAGES)
                 and rew.shape == (k, n, N_OBJECTIVES), path, "sample arrays have inconsistent shapes")
        _require(bool(np.all(np.isfinite(obs))) and bool(np.all(np.isfinite(rew)))
                 and bool(np.all((act >= 0) & (act < 7))), path, "sample arrays hold invalid values")
        thetas = []
        for t, spec in enumerate(learner._specs):
            theta = payload[f"theta_{t}"]
            _require(isinstance(theta, torch.Tensor) and tuple(theta.shape) == (k, spec.n_params)
                     and bool(torch.isfinite(theta).all()), path, f"network {t} does not match the config")
            thetas.append(theta.to(torch.float32).contiguous())
        learner._grow(max(64, n))
        learner._observations[:, :n], learner._actions[:, :n], learner._rewards[:, :n] = obs, act, rew
        learner._count = counts
        learner._episodes = np.asarray(meta["episodes"], dtype=np.int64)
        learner._task_episodes = np.asarray(meta["task_episodes"], dtype=np.int64)
        learner._task_index = np.asarray(meta["task_index"], dtype=np.int64)
        for rng, state in zip(learner.act_rngs, meta["act_rngs"], strict=True):
            rng.bit_generator.state = state
        for rng, state in zip(learner.train_rngs, meta["train_rngs"], strict=True):
            rng.bit_generator.state = state
        learner.models = StageModels(tuple(thetas), np.asarray(meta["models_trained"], dtype=bool),
                                     np.asarray(meta["models_episodes_used"], dtype=np.int64),
                                     payload["fit_loss"].numpy().copy(), payload["fit_iterations"].numpy().copy())
        extra = json.loads(payload.get("extra_json", "{}"))
        _require(isinstance(extra, dict), path, "extra data is not a JSON object")
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: damaged checkpoint ({type(exc).__name__}: {exc})") from None
    # Last, so that a structural problem is reported by name; a value change shows only here.
    _require(payload.get("digest") == payload_digest(payload), path,
             "content does not match its digest (the file was modified or damaged)")
    return learner, extra
