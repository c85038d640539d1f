"""A run's final policy, saved with its result and loadable without running code.

A policy file is what ``torch.save`` writes for a dict of tensors, numbers, strings and plain
containers only, so ``torch.load(path, weights_only=True)`` reads it:

* ``format``: ``"tdterm-policy-1"``; ``algorithm``; ``config``: the run's RunConfig as a dict;
* ``layers``: the actor's fp32 weights and biases, ``[W0, b0, W1, b1, ...]``, W (in, out) and
  b (1, out), ``activation`` between layers (``relu`` or ``tanh``);
* ``head``: how the last layer's output becomes an action: ``"tanh"`` (SAC: the output is the
  mean and log-std of a tanh-Gaussian; the deterministic action is tanh(mean)) or ``"clip"``
  (PPO: the output is the mean, clipped to [-1, 1]); ``log_std`` (PPO) the policy's log-std;
* ``observation_space``, ``action_space``: shape, low and high of the env's spaces (actions
  are in [-1, 1], the env's own range rescaled);
* ``obs_norm`` (PPO with ``normalize_obs``): the observation statistics the network reads its
  input through, ``{"mean", "var"}`` (float64) and ``clip``: the input is
  ``clip((obs - mean) / sqrt(var + 1e-8), -clip, clip)`` (:func:`normalize_observation`).

:class:`Policy` acts exactly as the learner's test policy did (the same NumPy operations on the
same weights), so rerunning the run's test episodes gives its stored test median.
"""

from __future__ import annotations

import io
import stat
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "tdterm-policy-1"
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SAC's clamp of the log-std
NORM_EPSILON = 1e-8  # in sqrt(var + eps) of observation and reward normalization


def observation_scale(var: np.ndarray) -> np.ndarray:
    """``sqrt(var + eps)``, what :func:`normalize_observation` divides by."""
    return np.sqrt(var + NORM_EPSILON)


def normalize_observation(
    obs: np.ndarray, mean: np.ndarray, var: np.ndarray, clip: float, std: np.ndarray | None = None
) -> np.ndarray:
    """``clip((obs - mean) / sqrt(var + eps), -clip, clip)`` in float64, as float32: the input
    of a network trained with observation normalization, in training and from a saved policy
    (``std``: ``observation_scale(var)`` where the caller keeps it). The clip is minimum(maximum)
    -- np.clip's result, without its cost on a small array."""
    x = (np.asarray(obs, np.float64) - mean) / (observation_scale(var) if std is None else std)
    return np.minimum(np.maximum(x, -clip), clip).astype(np.float32)


def space_dict(space) -> dict:
    return {
        "shape": [int(d) for d in space.shape],
        "low": np.asarray(space.low, np.float64).ravel().tolist(),
        "high": np.asarray(space.high, np.float64).ravel().tolist(),
    }


def policy_bytes(
    *, algorithm: str, config: dict, layers: list, activation: str, head: str, env, log_std=None, obs_norm=None
) -> bytes:
    """A policy file's bytes (``layers``: fp32 tensors [W0, b0, ...] of one network;
    ``obs_norm``: the observation statistics, if the network reads normalized observations)."""
    import torch  # noqa: PLC0415  (torch loads on first use)

    state = {
        "format": FORMAT,
        "algorithm": algorithm,
        "config": config,
        "layers": [torch.as_tensor(t, dtype=torch.float32).clone().contiguous() for t in layers],
        "activation": activation,
        "head": head,
        "act_dim": int(np.prod(env.action_space.shape)),
        "observation_space": space_dict(env.observation_space),
        "action_space": space_dict(env.action_space),
    }
    if log_std is not None:
        state["log_std"] = torch.as_tensor(log_std, dtype=torch.float32).clone().reshape(-1)
    if obs_norm is not None:
        state["obs_norm"] = {
            "mean": torch.as_tensor(obs_norm["mean"], dtype=torch.float64).clone().reshape(-1),
            "var": torch.as_tensor(obs_norm["var"], dtype=torch.float64).clone().reshape(-1),
            "clip": float(obs_norm["clip"]),
        }
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def numpy_mlp(
    layers: Sequence[tuple[np.ndarray, np.ndarray]], x: np.ndarray, activation: str, cache: list | None = None
) -> np.ndarray:
    """An MLP's forward pass in NumPy fp32: ``x @ W + b`` a layer, ``activation`` between them
    (:meth:`StackedMLP.numpy_forward`, and a saved policy's :class:`tdterm.train.policy.Policy`)."""
    x = np.asarray(x, np.float32)
    last = len(layers) - 1
    for i, (weight, bias) in enumerate(layers):
        if cache is not None:
            cache.append(x)
        x = x @ weight + bias
        if i < last:
            if activation == "relu":
                np.maximum(x, 0.0, out=x)
            else:
                np.tanh(x, out=x)
    return x


def _obs_norm(norm: Any, observation_space: Any) -> dict | None:
    """A policy file's observation statistics as NumPy, checked: a malformed entry (a crafted
    file) is a ValueError naming it, not a failure mid-episode."""
    if norm is None:
        return None
    import torch  # noqa: PLC0415  (torch loads on first use)

    size = int(np.prod(observation_space["shape"])) if isinstance(observation_space, dict) else -1
    ok = isinstance(norm, dict) and all(
        isinstance(norm.get(k), torch.Tensor) and norm[k].dtype == torch.float64 and tuple(norm[k].shape) == (size,)
        for k in ("mean", "var")
    )
    clip = norm.get("clip") if isinstance(norm, dict) else None
    if not ok or not isinstance(clip, float) or not clip > 0 or not np.isfinite(clip):
        raise ValueError("malformed policy file: obs_norm must hold float64 mean and var of the observation's size "
                         "and a positive clip")  # fmt: skip
    if not (torch.isfinite(norm["mean"]).all() and (norm["var"] >= 0).all() and torch.isfinite(norm["var"]).all()):
        raise ValueError("malformed policy file: obs_norm's mean and var must be finite, var non-negative")
    return {"mean": norm["mean"].numpy(), "var": norm["var"].numpy(), "clip": clip}


# What a policy file may hold. tdterm's largest networks (SAC, 256 hidden, the biggest task)
# are under a megabyte; these bounds leave room for far larger ones while refusing, before
# allocating, a file that would unpack to gigabytes.
MAX_POLICY_BYTES = 64 << 20  # the file, and the sum of its archive's members unpacked
MAX_ELEMENTS = 1 << 24  # numbers in one tensor
MAX_DIM = 1 << 16  # an observation's or action's size, a layer's width
MAX_LAYERS = 64


def _malformed(what: str) -> ValueError:
    return ValueError(f"malformed policy file: {what}")


def _policy_bytes(source: Any) -> bytes:
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
    elif isinstance(source, Path):
        info = source.stat()
        if not stat.S_ISREG(info.st_mode):
            raise _malformed(f"{str(source)!r} is not a regular file")
        with open(source, "rb") as f:
            data = f.read(MAX_POLICY_BYTES + 1)
    else:  # a str is never taken for a path: a database's TEXT column is not a file name
        raise _malformed(f"a policy is bytes, got {type(source).__name__}")
    if len(data) > MAX_POLICY_BYTES:
        raise _malformed(f"over {MAX_POLICY_BYTES} bytes")
    return data


def _check_archive(data: bytes) -> None:
    """torch.save's zip archive: what its members say they unpack to, bounded, read from the
    archive's directory before any member is unpacked."""

    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            members = archive.infolist()
    except (zipfile.BadZipFile, ValueError, OSError) as exc:
        raise _malformed(f"not a torch.save archive ({exc})") from None
    if len(members) > 4 * MAX_LAYERS + 64:
        raise _malformed(f"{len(members)} archive members")
    if sum(m.file_size for m in members) > MAX_POLICY_BYTES:
        raise _malformed(f"its archive unpacks to over {MAX_POLICY_BYTES} bytes")


def _dims(value: Any, what: str) -> list[int]:
    if not isinstance(value, (list, tuple)) or len(value) > 8:
        raise _malformed(f"{what} must be a short list of sizes")
    if not all(isinstance(d, int) and not isinstance(d, bool) and 0 < d <= MAX_DIM for d in value):
        raise _malformed(f"{what} must be sizes in [1, {MAX_DIM}]")
    return list(value)


def _tensor(value: Any, what: str, dtype) -> Any:
    """A dense tensor of ``dtype`` whose storage holds every number it shows (a stride-0 or
    overlapping view would grow to its full size at its first copy)."""
    import torch  # noqa: PLC0415  (torch loads on first use)

    if not isinstance(value, torch.Tensor) or value.dtype != dtype or value.layout != torch.strided:
        raise _malformed(f"{what} must be a {dtype} tensor")
    if value.dim() > 2 or value.numel() > MAX_ELEMENTS or not value.is_contiguous():
        raise _malformed(f"{what} must be a dense tensor of at most 2 dimensions and {MAX_ELEMENTS} numbers")
    if value.untyped_storage().nbytes() < value.numel() * value.element_size():
        raise _malformed(f"{what} shows more numbers than it stores")
    return value


def check_state(state: Any) -> None:
    """A loaded policy file's structure, every field's type and size: the layers a chain of
    fp32 (in, out) weights and (1, out) biases from the observation's size to the head's, the
    spaces' shapes and bounds of their sizes, ``log_std`` of the action's. A ValueError
    naming the first thing wrong."""
    import torch  # noqa: PLC0415  (torch loads on first use)

    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"not a tdterm policy file (format {FORMAT})")
    for key in ("algorithm", "activation", "head"):
        if not isinstance(state.get(key), str):
            raise _malformed(f"{key} must be a string")
    if state["activation"] not in ("relu", "tanh") or state["head"] not in ("tanh", "clip"):
        raise _malformed("activation must be relu or tanh, head tanh or clip")
    if not isinstance(state.get("config"), dict):
        raise _malformed("config must be a dict")
    spaces = {}
    for key in ("observation_space", "action_space"):
        space = state.get(key)
        if not isinstance(space, dict):
            raise _malformed(f"{key} must be a dict")
        size = int(np.prod(_dims(space.get("shape"), f"{key}'s shape")))
        if size > MAX_DIM:
            raise _malformed(f"{key} holds {size} numbers, over {MAX_DIM}")
        for bound in ("low", "high"):
            values = space.get(bound)
            if not isinstance(values, list) or len(values) != size:
                raise _malformed(f"{key}'s {bound} must list {size} numbers")
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
                raise _malformed(f"{key}'s {bound} must be numbers")
        spaces[key] = size
    act_dim = state.get("act_dim")
    if isinstance(act_dim, bool) or not isinstance(act_dim, int) or act_dim != spaces["action_space"]:
        raise _malformed(f"act_dim must be the action space's size {spaces['action_space']}, got {act_dim!r}")
    layers = state.get("layers")
    if not isinstance(layers, list) or not layers or len(layers) % 2 or len(layers) > 2 * MAX_LAYERS:
        raise _malformed(f"layers must be [W0, b0, W1, b1, ...], at most {MAX_LAYERS} layers")
    width = spaces["observation_space"]
    for i in range(0, len(layers), 2):
        weight = _tensor(layers[i], f"layer {i // 2}'s weight", torch.float32)
        bias = _tensor(layers[i + 1], f"layer {i // 2}'s bias", torch.float32)
        if weight.dim() != 2 or weight.shape[0] != width or tuple(bias.shape) != (1, weight.shape[1]):
            raise _malformed(f"layer {i // 2} must map {width} inputs: W ({width}, out), b (1, out)")
        width = weight.shape[1]
    head = act_dim * (2 if state["head"] == "tanh" else 1)
    if width != head:
        raise _malformed(f"the last layer gives {width} outputs, the {state['head']} head reads {head}")
    log_std = state.get("log_std")
    if log_std is not None:
        if tuple(_tensor(log_std, "log_std", torch.float32).shape) != (act_dim,):
            raise _malformed(f"log_std must hold the action's {act_dim} numbers")
    norm = state.get("obs_norm")
    if norm is not None:
        if not isinstance(norm, dict):
            raise _malformed("obs_norm must be a dict")
        for key in ("mean", "var"):
            _tensor(norm.get(key), f"obs_norm's {key}", torch.float64)


@dataclass
class Policy:
    algorithm: str
    config: dict
    layers: list  # [(W (in, out), b (1, out))] NumPy fp32
    activation: str
    head: str
    act_dim: int
    observation_space: dict
    action_space: dict
    log_std: np.ndarray | None = None
    obs_norm: dict | None = None  # {"mean", "var"} NumPy float64 and "clip"

    @classmethod
    def load(cls, source: bytes | Path) -> Policy:
        """From a policy file's bytes (or a path to one: read as at most
        :data:`MAX_POLICY_BYTES` of a regular file), ``torch.load(weights_only=True)``, every
        size checked before anything of its size is allocated: a damaged or crafted file is a
        ValueError naming what is wrong (:func:`check_state`), never a memory exhaustion."""
        import torch  # noqa: PLC0415  (torch loads on first use)

        data = _policy_bytes(source)
        _check_archive(data)
        try:
            state = torch.load(io.BytesIO(data), weights_only=True)
        except Exception as exc:  # a damaged archive, a pickle weights_only refuses
            raise ValueError(f"malformed policy file: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}") from None
        check_state(state)
        blocks = [t.numpy() for t in state["layers"]]
        log_std = state.get("log_std")
        norm = _obs_norm(state.get("obs_norm"), state["observation_space"])
        return cls(
            algorithm=state["algorithm"],
            config=state["config"],
            layers=list(zip(blocks[0::2], blocks[1::2])),
            activation=state["activation"],
            head=state["head"],
            act_dim=int(state["act_dim"]),
            observation_space=state["observation_space"],
            action_space=state["action_space"],
            log_std=None if log_std is None else log_std.numpy(),
            obs_norm=norm,
        )

    def _output(self, obs: np.ndarray) -> np.ndarray:
        if self.obs_norm is not None:
            obs = normalize_observation(obs, self.obs_norm["mean"], self.obs_norm["var"], self.obs_norm["clip"])
        return numpy_mlp(self.layers, obs, self.activation)[0]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic action for one observation: what the run's test episodes used."""
        x = self._output(obs)
        if self.head == "tanh":
            return np.tanh(x[: self.act_dim])
        return np.minimum(np.maximum(x, -1.0), 1.0)

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A stochastic action: the policy's Gaussian (tanh-squashed for SAC, clipped for PPO)."""
        x = self._output(obs)
        if self.head == "tanh":
            mean, log_std = x[: self.act_dim], np.clip(x[self.act_dim :], LOG_STD_MIN, LOG_STD_MAX)
            return np.tanh(mean + np.exp(log_std) * rng.standard_normal(self.act_dim))
        std = np.exp(self.log_std) if self.log_std is not None else 0.0
        return np.clip(x + std * rng.standard_normal(self.act_dim), -1.0, 1.0)
