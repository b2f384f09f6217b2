"""The checkpoint file: a checksummed header, then a ``torch.save`` payload that loads with ``weights_only=True``.

A checkpoint file is::

    metarelabel-checkpoint\\n
    {"format": 4, "sha256": "<hex of the payload>", "size": <bytes of the payload>}\\n
    <payload: torch.save of the state>

The payload holds only what PyTorch's restricted unpickler accepts (``weights_only=True``): tensors, dicts, lists,
tuples, strings, numbers, booleans and None. NumPy arrays are stored as ``{"__ndarray__": uint8 tensor, "dtype",
"shape"}`` and rebuilt on load, so loading never imports or calls anything named in the file: a crafted file cannot
run code. The SHA-256 of the payload is checked before the payload is unpickled, so a damaged file (a flipped bit,
a truncated copy) is refused instead of loading changed numbers. Files are written atomically
(:func:`metarelabel.io.atomic_write_bytes`: temporary file, fsync, rename, fsync of the directory). Only a regular
file is read: a FIFO, a device or a directory in its place is refused without being opened for reading
(:func:`metarelabel.rundir.read_plain_file`).

A checksum only proves that the file is what its writer wrote, so what it holds is checked too before anything is
restored (:func:`check_state`): every key, type and shape against the state of a freshly built run of the same
config (the agent's weights and optimizer moments, the RNG states, the task split, the buffers' arrays), and the
counters' ranges (``0 <= iteration <= collect.num_iterations``, ``log_rows == iteration``, ...).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from metarelabel.io import atomic_write_bytes
from metarelabel.rundir import NotPlainFile, read_plain_file

__all__ = ["CHECKPOINT_FORMAT", "MAGIC", "CheckpointError", "check_state", "read_checkpoint", "write_checkpoint"]

CHECKPOINT_FORMAT = 4
"""4: checksummed header, payload loadable with ``weights_only=True`` (NumPy arrays as tensors), the last
evaluation's raw results. 3: per-algorithm config sections, the behaviour policy's pre-tanh action in the buffers,
the strategy's torch generator."""

MAGIC = b"metarelabel-checkpoint\n"
_HEADER_MAX = 4096
_ND = "__ndarray__"


class CheckpointError(ValueError):
    """A checkpoint cannot be used: truncated, corrupted, from another config or format version, or unsafe."""


def _encode(obj: Any) -> Any:
    """``obj`` with every NumPy array (and NumPy scalar) replaced by a tensor-holding marker dict."""
    import torch

    if isinstance(obj, np.ndarray | np.generic):
        a = np.asarray(obj)
        if a.dtype.hasobject:
            raise TypeError(f"checkpoints cannot hold NumPy arrays of dtype {a.dtype}")
        flat = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
        return {_ND: torch.from_numpy(flat.copy()), "dtype": a.dtype.str, "shape": list(a.shape)}
    if isinstance(obj, dict):
        if _ND in obj:
            raise TypeError(f"checkpoint dicts cannot use the reserved key {_ND!r}")
        return type(obj)((k, _encode(v)) for k, v in obj.items())
    if isinstance(obj, list):
        return [_encode(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_encode(v) for v in obj)
    return obj


def _decode(obj: Any) -> Any:
    if isinstance(obj, dict):
        if _ND in obj:
            flat = obj[_ND].cpu().numpy()
            return flat.view(np.dtype(obj["dtype"])).reshape(obj["shape"])
        return type(obj)((k, _decode(v)) for k, v in obj.items())
    if isinstance(obj, list):
        return [_decode(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_decode(v) for v in obj)
    return obj


def encode_checkpoint(state: dict[str, Any]) -> bytes:
    """The bytes of a checkpoint file holding ``state`` (header and payload)."""
    import torch

    buf = io.BytesIO()
    torch.save(_encode(state), buf)
    payload = buf.getvalue()
    header = {"format": CHECKPOINT_FORMAT, "sha256": hashlib.sha256(payload).hexdigest(), "size": len(payload)}
    return MAGIC + json.dumps(header).encode() + b"\n" + payload


def write_checkpoint(state: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """Atomically write ``state`` to ``path`` as a checksummed checkpoint file."""
    atomic_write_bytes(path, encode_checkpoint(state))


def read_checkpoint(
    path: str | os.PathLike[str], map_location: Any = "cpu", within: str | os.PathLike[str] | None = None
) -> dict[str, Any]:
    """Read, verify and safely unpickle a checkpoint file.

    Args:
        path: the checkpoint file; it must be a regular file (a symlink to one is followed).
        within: the run directory: a symlink out of it is refused.

    Raises:
        CheckpointError: the file is not a regular file, unreadable, not a checkpoint of this format, fails its
            checksum, or holds anything beyond plain containers, numbers, strings and tensors. The message names
            the file. What it holds is checked against its run by :func:`check_state`.
    """
    import pickle

    import torch

    path = Path(path)
    try:
        data = read_plain_file(path, None if within is None else Path(within))
    except NotPlainFile as e:
        raise CheckpointError(f"checkpoint {path} is {e}, not a checkpoint file; refused") from None
    except OSError as e:
        raise CheckpointError(f"checkpoint {path} cannot be read ({e.strerror or e})") from e
    if not data.startswith(MAGIC):
        if data.startswith(b"PK\x03\x04"):
            raise CheckpointError(
                f"checkpoint {path} was written by an earlier version of metarelabel (format 3 or older, no "
                f"checksum); this version reads format {CHECKPOINT_FORMAT} only: retrain, or use the version "
                "that wrote it"
            )
        raise CheckpointError(f"{path} is not a metarelabel checkpoint")
    end = data.find(b"\n", len(MAGIC), len(MAGIC) + _HEADER_MAX)
    try:
        if end < 0:
            raise ValueError("no header line")
        header = json.loads(data[len(MAGIC) : end])
        fmt, digest, size = header["format"], header["sha256"], header["size"]
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"checkpoint {path} has a damaged header ({e})") from e
    if fmt != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path} has format version {fmt}, this version reads {CHECKPOINT_FORMAT}")
    payload = data[end + 1 :]
    if len(payload) != size:
        raise CheckpointError(f"checkpoint {path} is truncated or corrupted ({len(payload)} of {size} bytes)")
    if hashlib.sha256(payload).hexdigest() != digest:
        raise CheckpointError(f"checkpoint {path} is corrupted (its SHA-256 does not match its header)")
    try:
        state = torch.load(io.BytesIO(payload), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"checkpoint {path} holds objects a checkpoint may not hold, refused ({first})") from e
    except Exception as e:  # torch raises many types for a damaged payload
        raise CheckpointError(f"checkpoint {path} is truncated or corrupted ({type(e).__name__}: {e})") from e
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a metarelabel checkpoint of format {CHECKPOINT_FORMAT}")
    try:
        return _decode(state)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise CheckpointError(f"checkpoint {path} has a damaged array ({e})") from e


# ---------------------------------------------------------------------------------------------- the state's schema

_TOP = (
    "format",
    "config_hash",
    "config",
    "iteration",
    "phase",
    "train_done",
    "env_steps",
    "grad_steps",
    "log_rows",
    "loss_sums",
    "diag_sums",
    "relabeler",
    "iter_times",
    "last_eval",
    "last_results",
    "collect_hits",
    "found",
    "agent",
    "rngs",
    "split",
    "rl_buffer",
    "enc_buffer",
)
"""The keys of a run's state (``Trainer.state``)."""


class _Bad(Exception):
    """What is wrong with a state, as ``where: what`` (internal to :func:`check_state`)."""


def _is_int(v: Any) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool | np.bool_)


def _what(v: Any) -> str:
    import torch

    if isinstance(v, torch.Tensor | np.ndarray):
        return f"a {type(v).__name__} of shape {tuple(v.shape)} and dtype {v.dtype}"
    return f"{type(v).__name__} {v!r}"[:80]


def _same_keys(v: dict[str, Any], keys: Any, where: str) -> None:
    """_Bad naming the first of ``keys`` that ``v`` lacks, else the first key of ``v`` not among them."""
    missing = [k for k in keys if k not in v]
    if missing:
        raise _Bad(f"{where} has no {missing[0]!r}")
    extra = [k for k in v if k not in keys]
    if extra:
        raise _Bad(f"{where} has an unexpected key {extra[0]!r}")


def _like(v: Any, ref: Any, where: str, loose: bool = False) -> None:
    """``v`` has ``ref``'s structure: the same keys, container kinds, number kinds, and tensor/array shapes
    (``loose``: arrays and tensors of any size along their axes, lists of any length, anything where ``ref`` is
    None; for the strategy's state and the buffers, whose sizes grow and whose loaders check the rest)."""
    import torch

    if isinstance(ref, torch.Tensor | np.ndarray):
        kind = "tensor" if isinstance(ref, torch.Tensor) else "array"
        if not isinstance(v, type(ref)):
            raise _Bad(f"{where} is {_what(v)}, expected a {kind}")
        shape_ok = v.ndim == ref.ndim if loose else tuple(v.shape) == tuple(ref.shape)
        if isinstance(ref, torch.Tensor):
            dtype_ok = v.dtype == ref.dtype or (v.dtype.is_floating_point and ref.dtype.is_floating_point)
        else:
            dtype_ok = str(v.dtype.kind) == str(ref.dtype.kind)  # type: ignore[union-attr]
        if not (shape_ok and dtype_ok):
            raise _Bad(f"{where} is {_what(v)}, the run's is {_what(ref)}")
    elif isinstance(ref, dict):
        if not isinstance(v, dict):
            raise _Bad(f"{where} is {_what(v)}, expected a dict")
        _same_keys(v, ref, where)
        for k in ref:
            _like(v[k], ref[k], f"{where}.{k}", loose)
    elif isinstance(ref, list | tuple):
        if not isinstance(v, list | tuple):
            raise _Bad(f"{where} is {_what(v)}, expected a list")
        if not loose:
            if len(v) != len(ref):
                raise _Bad(f"{where} has {len(v)} entries, expected {len(ref)}")
            for i, (x, r) in enumerate(zip(v, ref, strict=True)):
                _like(x, r, f"{where}[{i}]")
    elif ref is None:
        if v is not None and not loose:
            raise _Bad(f"{where} is {_what(v)}, expected None")
    elif isinstance(ref, bool | np.bool_):
        if not isinstance(v, bool | np.bool_):
            raise _Bad(f"{where} is {_what(v)}, expected a boolean")
    elif _is_int(ref):
        if not _is_int(v):
            raise _Bad(f"{where} is {_what(v)}, expected an integer")
    elif _is_num(ref):
        if not _is_num(v):
            raise _Bad(f"{where} is {_what(v)}, expected a number")
    elif isinstance(ref, str) and not isinstance(v, str):
        raise _Bad(f"{where} is {_what(v)}, expected a string")


def _int_in(v: Any, where: str, low: int, high: int | None = None) -> int:
    if not _is_int(v):
        raise _Bad(f"{where} is {_what(v)}, expected an integer")
    if v < low or (high is not None and v > high):
        raise _Bad(f"{where} is {v}, must be in [{low}, {'inf' if high is None else high}]")
    return int(v)


def _dict_of(v: Any, where: str, check: Any) -> None:
    if not isinstance(v, dict):
        raise _Bad(f"{where} is {_what(v)}, expected a dict")
    for k, x in v.items():
        if not isinstance(k, str):
            raise _Bad(f"{where} has a key {k!r} that is not a string")
        check(x, f"{where}.{k}")


def _number(v: Any, where: str) -> None:
    if not _is_num(v):
        raise _Bad(f"{where} is {_what(v)}, expected a number")


def _scalar_tensor(v: Any, where: str) -> None:
    import torch

    if not isinstance(v, torch.Tensor) or v.numel() != 1:
        raise _Bad(f"{where} is {_what(v)}, expected a scalar tensor")


def _diag_sum(v: Any, where: str) -> None:
    if not (isinstance(v, list | tuple) and len(v) == 2 and _is_num(v[0]) and _is_int(v[1]) and v[1] >= 0):
        raise _Bad(f"{where} is {_what(v)}, expected [sum, count]")


def _result(v: Any, where: str) -> None:
    keys = ("returns", "success", "played", "n_nominal")
    if not isinstance(v, dict) or sorted(v) != sorted(keys):
        raise _Bad(f"{where} is {_what(v)}, expected a dict of {', '.join(keys)}")
    arrays = [v[k] for k in keys[:3]]
    if not all(isinstance(a, np.ndarray) and a.ndim == 3 and a.shape == arrays[0].shape for a in arrays):
        raise _Bad(f"{where}: returns, success and played must be [tasks, runs, trajectories] arrays alike")
    if arrays[0].dtype.kind != "f" or v["played"].dtype != bool or v["success"].dtype != bool:
        raise _Bad(f"{where}: returns must be floats, success and played booleans")
    least = int(v["played"].sum(-1).min()) if v["played"].size else 0
    _int_in(v["n_nominal"], f"{where}.n_nominal", 1, max(least, 1))
    if least < 1:
        raise _Bad(f"{where}: a run played no trajectory")


def _optimizer(v: Any, ref: dict[str, Any], shapes: list[tuple[int, ...]], where: str) -> None:
    """A torch optimizer's ``state_dict`` for the same parameters as ``ref``'s; ``shapes``: each parameter's."""
    import torch

    if not isinstance(v, dict) or sorted(v) != ["param_groups", "state"]:
        raise _Bad(f"{where} is {_what(v)}, expected an optimizer state (state, param_groups)")
    groups, ref_groups = v["param_groups"], ref["param_groups"]
    if not isinstance(groups, list) or len(groups) != len(ref_groups):
        raise _Bad(f"{where}.param_groups is not {len(ref_groups)} parameter groups")
    for i, (g, rg) in enumerate(zip(groups, ref_groups, strict=True)):
        if not isinstance(g, dict) or g.get("params") != rg["params"]:
            raise _Bad(f"{where}.param_groups[{i}] is not a group of the run's parameters {rg['params']}")
        for k, rv in rg.items():
            if k != "params" and k in g and rv is not None and g[k] is not None:
                _like(g[k], rv, f"{where}.param_groups[{i}].{k}")
    state = v["state"]
    if not isinstance(state, dict):
        raise _Bad(f"{where}.state is {_what(state)}, expected a dict")
    for pid, entry in state.items():
        if not _is_int(pid) or not 0 <= pid < len(shapes):
            raise _Bad(f"{where}.state has an entry {pid!r} for no parameter")
        if not isinstance(entry, dict):
            raise _Bad(f"{where}.state[{pid}] is {_what(entry)}, expected a dict")
        for k, t in entry.items():
            if not isinstance(t, torch.Tensor):
                raise _Bad(f"{where}.state[{pid}].{k} is {_what(t)}, expected a tensor")
            if t.ndim and tuple(t.shape) != shapes[pid]:
                raise _Bad(f"{where}.state[{pid}].{k} has shape {tuple(t.shape)}, its parameter {shapes[pid]}")


def _agent(v: Any, ref: dict[str, Any], optimizers: dict[str, list[tuple[int, ...]]]) -> None:
    if not isinstance(v, dict):
        raise _Bad(f"agent is {_what(v)}, expected a dict")
    _same_keys(v, ref, "agent")
    for k, r in ref.items():
        if k == "modules":
            _like(v[k], r, "agent.modules")
        elif k in optimizers:
            _optimizer(v[k], r, optimizers[k], f"agent.{k}")
        else:
            _like(v[k], r, f"agent.{k}", loose=True)


def check_state(
    state: dict[str, Any],
    reference: dict[str, Any],
    path: str | os.PathLike[str],
    num_iterations: int,
    steps_per_iteration: int,
    optimizers: dict[str, list[tuple[int, ...]]],
) -> None:
    """Check a checkpoint's state against its run before anything is restored; CheckpointError, one line naming
    the file and the first thing that is wrong.

    Args:
        state: what :func:`read_checkpoint` returned.
        reference: the state of a freshly built run of the same config (``Trainer.state``); it must hold at least
            ``agent`` and ``split``, and every part it holds is compared: ``agent.modules``, the RNG states and
            the split exactly (keys, kinds, shapes), the strategy and the buffers in structure (keys and kinds;
            their loaders check sizes).
        num_iterations, steps_per_iteration: the config's ``collect.num_iterations`` and
            ``collect.num_train_steps_per_itr`` (the counters' upper bounds).
        optimizers: for each optimizer of the agent, the shape of each of its parameters, in its numbering.
    """
    try:
        _check(state, reference, num_iterations, steps_per_iteration, optimizers)
    except _Bad as e:
        raise CheckpointError(f"checkpoint {path} does not fit its run: {e}; refused") from None


def _check(
    state: dict[str, Any],
    ref: dict[str, Any],
    num_iterations: int,
    steps: int,
    optimizers: dict[str, list[tuple[int, ...]]],
) -> None:
    _same_keys(state, _TOP, "it")
    for k in ("config_hash", "phase"):
        if not isinstance(state[k], str):
            raise _Bad(f"{k} is {_what(state[k])}, expected a string")
    if not isinstance(state["config"], dict):
        raise _Bad(f"config is {_what(state['config'])}, expected a dict")
    it = _int_in(state["iteration"], "iteration", 0, num_iterations)
    if state["phase"] not in ("collect", "train") or (it == num_iterations and state["phase"] != "collect"):
        raise _Bad(f"phase is {state['phase']!r} at iteration {it}, expected 'collect' or 'train' (unfinished)")
    done = _int_in(state["train_done"], "train_done", 0, steps if state["phase"] == "train" else 0)
    del done
    for k in ("env_steps", "grad_steps"):
        _int_in(state[k], k, 0)
    _int_in(state["log_rows"], "log_rows", it, it)  # one row per completed iteration
    _dict_of(state["loss_sums"], "loss_sums", _scalar_tensor)
    _dict_of(state["diag_sums"], "diag_sums", _diag_sum)
    _dict_of(state["iter_times"], "iter_times", _number)
    _dict_of(state["last_eval"], "last_eval", _number)
    _dict_of(state["last_results"], "last_results", _result)
    hits = state["collect_hits"]
    if not (isinstance(hits, list | tuple) and len(hits) == 2 and all(_is_int(h) and h >= 0 for h in hits)):
        raise _Bad(f"collect_hits is {_what(hits)}, expected [hits, episodes]")
    if hits[0] > hits[1]:
        raise _Bad(f"collect_hits {list(hits)} counts more hits than episodes")
    _like(state["split"], ref["split"], "split")
    n_train = ref["split"]["train"].shape[0]
    found = state["found"]
    if not isinstance(found, np.ndarray) or found.dtype != bool or found.shape != (n_train,):
        raise _Bad(f"found is {_what(found)}, expected [{n_train}] booleans")
    _agent(state["agent"], ref["agent"], optimizers)
    if "rngs" in ref:
        _like(state["rngs"], ref["rngs"], "rngs")
    elif not isinstance(state["rngs"], dict):
        raise _Bad(f"rngs is {_what(state['rngs'])}, expected a dict")
    for k in ("relabeler", "rl_buffer", "enc_buffer"):
        if k in ref:
            if state[k] is None and k != "relabeler" and state["rl_buffer"] is None and state["enc_buffer"] is None:
                continue  # checkpoint_buffers=false: loads for evaluation, refused for a resume
            _like(state[k], ref[k], k, loose=True)
