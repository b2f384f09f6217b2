"""Per-task replay storage: numpy arrays indexed ``[task, slot]``, one ring buffer per task.

PEARL (oyster) keeps two ``MultiTaskReplayBuffer``s with one ``SimpleReplayBuffer`` per train task:
the *RL buffer* keeps everything a task ever collected, the *encoder buffer* only the task's most recent
collection round (it is cleared before each round). Both are plain :class:`TaskReplay` instances here; the
difference is only in how the training loop calls :meth:`TaskReplay.clear`.

Design notes:

* Storage is float32 (bool for flags) and grows on demand: the slot axis starts at
  ``min(initial_capacity, capacity)`` and doubles (capped at ``capacity``) when some task needs more room, so
  memory follows the data rather than a 1e6-row float64 preallocation.
* A task's ring only wraps once it holds ``capacity`` transitions. Every task has its own write counter
  ``count`` (steps written since the last :meth:`~TaskReplay.clear`); absolute step ``a`` lives in slot
  ``a % capacity``, and the retained steps are exactly ``[count - size, count)``.
* Episode boundaries are kept per slot (absolute start, length and the per-task episode serial number), plus
  a small per-task ring *episode log* of the absolute starts of the whole episodes still stored. Episodes of
  one task tile its absolute step range contiguously, so the whole episodes are exactly the ones whose start
  is retained, and they form a contiguous range of serial numbers ``[first, head)``.
* All sampling is one ``rng.integers`` call plus one fancy-index gather over ``[task_ids[:, None], slot]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import fields

import numpy as np

from metarelabel.data.types import STEP_FIELDS, Episodes, Transitions

_INDEX_FIELDS = ("ep_start", "ep_len", "ep_id")
TRANSITION_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(Transitions) if f.name in STEP_FIELDS)
"""Stored per-step fields that a sampled :class:`Transitions` carries (``reward`` is chosen by kind)."""
_INITIAL_LOG = 64


def _positive_int(value: object, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or int(value) < 1:
        raise ValueError(f"{what} must be a positive integer, got {value!r}")
    return int(value)


class TaskReplay:
    """A replay buffer per task, stored as ``[n_tasks, slots, ...]`` numpy arrays.

    Args:
        n_tasks: number of tasks (rows of the task axis); task ids are ``0..n_tasks-1``.
        capacity: maximum number of transitions kept per task; older ones are overwritten ring-style.
        obs_dim: observation size.
        action_dim: action size.
        reward_kinds: names of the reward arrays stored side by side (e.g. ``("dense", "sparse")``); every
            :class:`Episodes` added must provide all of them.
        initial_capacity: initial length of the slot axis (capped at ``capacity``); it doubles on demand.

    Raises:
        ValueError: on non-positive sizes, empty or duplicate ``reward_kinds``.
    """

    def __init__(
        self,
        n_tasks: int,
        capacity: int,
        obs_dim: int,
        action_dim: int,
        reward_kinds: tuple[str, ...] = ("dense", "sparse"),
        initial_capacity: int = 1024,
    ) -> None:
        self.n_tasks = _positive_int(n_tasks, "n_tasks")
        self.capacity = _positive_int(capacity, "capacity")
        self.obs_dim = _positive_int(obs_dim, "obs_dim")
        self.action_dim = _positive_int(action_dim, "action_dim")
        initial = _positive_int(initial_capacity, "initial_capacity")
        kinds = tuple(reward_kinds)
        if not kinds:
            raise ValueError("reward_kinds must name at least one reward kind")
        if not all(isinstance(k, str) and k for k in kinds):
            raise ValueError(f"reward_kinds must be non-empty strings, got {reward_kinds!r}")
        if len(set(kinds)) != len(kinds):
            raise ValueError(f"reward_kinds must be unique, got {kinds!r}")
        self.reward_kinds: tuple[str, ...] = kinds

        self._alloc = min(initial, self.capacity)
        self._log_alloc = min(_INITIAL_LOG, self.capacity)
        n, s = self.n_tasks, self._alloc
        # One array per stored per-step field of Episodes (data/types.py::STEP_FIELDS), plus one per reward kind.
        trailing = {"obs": (self.obs_dim,), "action": (self.action_dim,), "scalar": ()}
        self._data: dict[str, np.ndarray] = {
            name: np.zeros((n, s, *trailing[dim]), dtype) for name, (dim, dtype) in STEP_FIELDS.items()
        }
        self._rewards = {k: np.zeros((n, s), np.float32) for k in kinds}
        # Episode bounds per slot: absolute start of the slot's episode, its length, its per-task serial.
        self._ep_start = np.zeros((n, s), np.int64)
        self._ep_len = np.zeros((n, s), np.int32)
        self._ep_id = np.zeros((n, s), np.int64)
        # Episode log: start of the whole episode with serial e at [task, e % log_alloc], e in [first, head).
        self._log = np.zeros((n, self._log_alloc), np.int64)
        self._count = np.zeros(n, np.int64)  # steps written per task since its last clear
        self._ep_head = np.zeros(n, np.int64)  # episodes written per task since its last clear
        self._ep_first = np.zeros(n, np.int64)  # serial of the oldest whole episode still stored
        self._total_steps_added = 0

    # ------------------------------------------------------------------ properties

    @property
    def sizes(self) -> np.ndarray:
        """``[n_tasks]`` int64 number of transitions stored per task."""
        return np.minimum(self._count, self.capacity)

    def size(self, task_id: int) -> int:
        """Number of transitions stored for ``task_id``."""
        return int(self.sizes[self._check_task(task_id)])

    def n_episodes(self, task_id: int) -> int:
        """Number of *whole* episodes stored for ``task_id`` (partly overwritten ones do not count)."""
        t = self._check_task(task_id)
        return int(self._ep_head[t] - self._ep_first[t])

    @property
    def episode_counts(self) -> np.ndarray:
        """``[n_tasks]`` int64 number of whole episodes stored per task."""
        return self._ep_head - self._ep_first

    @property
    def total_steps_added(self) -> int:
        """Valid steps passed to :meth:`add` over the buffer's lifetime (not reset by :meth:`clear`)."""
        return self._total_steps_added

    @property
    def allocated_slots(self) -> int:
        """Current length of the slot axis (``<= capacity``)."""
        return self._alloc

    @property
    def nbytes(self) -> int:
        """Bytes held by all storage arrays (data, episode bounds and episode log)."""
        return int(sum(a.nbytes for a in self._arrays().values()) + self._log.nbytes)

    def __len__(self) -> int:
        return int(self.sizes.sum())

    def __repr__(self) -> str:
        return (
            f"TaskReplay(n_tasks={self.n_tasks}, capacity={self.capacity}, obs_dim={self.obs_dim}, "
            f"action_dim={self.action_dim}, reward_kinds={self.reward_kinds}, stored={len(self)}, "
            f"allocated_slots={self._alloc})"
        )

    # ------------------------------------------------------------------ writing

    def add(self, task_ids: np.ndarray, episodes: Episodes) -> None:
        """Append the valid steps of each episode to its task's ring.

        Rows are appended in order, so a task id may repeat within one call. Episodes with no valid step are
        ignored. If a task receives more than ``capacity`` steps, only the most recent ``capacity`` are kept
        and the episodes that lose their first step stop counting as whole episodes.

        Args:
            task_ids: ``[n]`` integer task id per episode.
            episodes: ``n`` episodes; ``episodes.rewards`` must contain every kind in ``reward_kinds``
                (extra kinds are ignored). ``valid`` must be a prefix mask.

        Raises:
            ValueError: on shape mismatches, out-of-range task ids, missing reward kinds or a non-prefix mask.
        """
        t_all = self._check_task_ids(task_ids)
        n, horizon = self._check_episodes(episodes, len(t_all))
        if n == 0 or horizon == 0:
            return
        lengths = episodes.lengths.astype(np.int64)
        rows = np.flatnonzero(lengths > 0)
        if rows.size == 0:
            return
        t, ln = t_all[rows], lengths[rows]

        # Offsets of each episode within its task for this call, keeping row order (stable sort by task).
        order = np.argsort(t, kind="stable")
        ts, ls = t[order], ln[order]
        excl = np.cumsum(ls) - ls
        group_first = np.r_[True, ts[1:] != ts[:-1]]
        group_pos = np.maximum.accumulate(np.where(group_first, np.arange(ts.size), 0))
        step_offset = np.empty_like(ln)
        step_offset[order] = excl - excl[group_pos]
        ep_rank = np.empty_like(ln)
        ep_rank[order] = np.arange(ts.size) - group_pos

        start = self._count[t] + step_offset  # [k] absolute start of each episode
        serial = self._ep_head[t] + ep_rank  # [k] per-task episode serial
        new_count = self._count + np.bincount(t, weights=ln, minlength=self.n_tasks).astype(np.int64)
        new_head = self._ep_head + np.bincount(t, minlength=self.n_tasks).astype(np.int64)
        self._grow_slots(int(min(new_count.max(), self.capacity)))

        # Flatten all valid steps: r = episode (in the kept-rows order), j = step within it.
        r = np.repeat(np.arange(rows.size), ln)
        j = np.arange(r.size) - np.repeat(np.cumsum(ln) - ln, ln)
        tr = t[r]
        a = start[r] + j
        # Steps overwritten within this very call are dropped so that no slot is written twice.
        keep = a >= new_count[tr] - self.capacity
        r, j, tr, a = r[keep], j[keep], tr[keep], a[keep]
        src = rows[r]
        at = self._write_rows(tr, a % self.capacity)
        for name, arr in self._data.items():
            self._view(arr)[at] = getattr(episodes, name)[src, j]
        for k in self.reward_kinds:
            self._view(self._rewards[k])[at] = episodes.rewards[k][src, j]
        self._view(self._ep_start)[at] = start[r]
        self._view(self._ep_len)[at] = ln[r]
        self._view(self._ep_id)[at] = serial[r]

        old_head = self._ep_head
        self._count, self._ep_head = new_count, new_head
        self._total_steps_added += int(ln.sum())
        self._ep_first = self._first_whole_episode()
        self._grow_log(old_head)
        # Log the new episodes that are still whole.
        whole = serial >= self._ep_first[t]
        self._log[t[whole], serial[whole] % self._log_alloc] = start[whole]

    def clear(self, task_ids: np.ndarray | Sequence[int] | int) -> None:
        """Empty the given tasks (memory is kept). PEARL clears a task's encoder buffer before collecting.

        Args:
            task_ids: a task id or ``[n]`` task ids (repeats are fine).
        """
        t = self._check_task_ids(np.atleast_1d(np.asarray(task_ids)))
        self._count[t] = 0
        self._ep_head[t] = 0
        self._ep_first[t] = 0

    # ------------------------------------------------------------------ sampling

    def sample_indices(self, task_ids: np.ndarray, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform slot indices with replacement, one row per requested task.

        Args:
            task_ids: ``[M]`` task ids (may repeat).
            batch_size: ``B`` transitions per task.
            rng: the random generator to draw from.

        Returns:
            ``[M, B]`` int64 slots; row ``i`` indexes task ``task_ids[i]``'s stored transitions.

        Raises:
            ValueError: if a requested task is empty.
        """
        t = self._check_task_ids(task_ids)
        b = _positive_int(batch_size, "batch_size")
        high = self._check_nonempty(t, self.sizes, "transitions")
        # Before a task wraps its steps are slots 0..size-1; once wrapped all capacity slots are valid.
        return rng.integers(0, high[:, None], size=(t.size, b), dtype=np.int64)

    def gather(self, task_ids: np.ndarray, slots: np.ndarray, reward_kind: str = "dense") -> Transitions:
        """Read transitions at ``[task_ids[:, None], slots]``.

        Args:
            task_ids: ``[M]`` task ids.
            slots: ``[M, B]`` slot indices (e.g. from :meth:`sample_indices`).
            reward_kind: which stored reward goes into ``Transitions.reward``.

        Returns:
            :class:`Transitions` of numpy arrays ``[M, B, ...]``; ``terminated``/``truncated`` as float32.
        """
        rew = self._reward_array(reward_kind)
        flat, shape = self._flat_index(task_ids, slots)
        stored = {
            name: self._take(self._data[name], flat, shape).astype(np.float32, copy=False) for name in TRANSITION_FIELDS
        }
        return Transitions(reward=self._take(rew, flat, shape), **stored)

    def gather_field(self, name: str, task_ids: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """Raw stored values of one field at ``[task_ids[:, None], slots]`` (e.g. ``success`` for relabeling).

        Args:
            name: a stored per-step field (``data/types.py::STEP_FIELDS``: obs, action, pre_tanh, ..., success),
                ``ep_start``, ``ep_len``, ``ep_id`` or ``reward/<kind>``.
            task_ids: ``[M]`` task ids.
            slots: ``[M, B]`` (or any shape broadcastable with ``[M, 1]``) slot indices.

        Returns:
            ``[M, B, ...]`` array in the storage dtype.
        """
        arrays = self._arrays()
        if name not in arrays:
            raise ValueError(f"unknown field {name!r}; known fields: {sorted(arrays)}")
        flat, shape = self._flat_index(task_ids, slots)
        return self._take(arrays[name], flat, shape)

    def sample(
        self, task_ids: np.ndarray, batch_size: int, rng: np.random.Generator, reward_kind: str = "dense"
    ) -> Transitions:
        """Draw ``batch_size`` transitions uniformly with replacement from each requested task.

        This is PEARL's RL batch (``sample_sac``), vectorised: one ``rng.integers`` call and one gather.

        Args:
            task_ids: ``[M]`` task ids (may repeat; each row is an independent draw).
            batch_size: ``B``.
            rng: the random generator to draw from.
            reward_kind: which stored reward to return as ``reward`` (oyster's RL batch always uses
                ``"dense"``).

        Returns:
            :class:`Transitions` of numpy arrays ``[M, B, ...]``.

        Raises:
            ValueError: if a requested task is empty or ``reward_kind`` is unknown.
        """
        self._reward_array(reward_kind)  # validate before drawing, so a bad kind does not consume randomness
        slots = self.sample_indices(task_ids, batch_size, rng)
        return self.gather(task_ids, slots, reward_kind)

    def sample_context(
        self, task_ids: np.ndarray, batch_size: int, rng: np.random.Generator, reward_kind: str = "dense"
    ) -> Transitions:
        """PEARL's encoder context: ``batch_size`` independent uniform draws with replacement per task.

        Semantics follow oyster's ``sample_context`` (non-recurrent encoder): the transitions are i.i.d.
        uniform draws from the task's store, *not* a contiguous sequence. Call it on the *encoder buffer*, a
        separate :class:`TaskReplay` whose task rows the training loop clears before each collection round for
        that task, so it holds only the task's latest round (plus the initial pool for tasks not yet
        resampled). Use ``reward_kind="sparse"`` for PEARL's sparse-reward setting. The draw is independent of
        any RL batch.

        Args:
            task_ids: ``[M]`` task ids.
            batch_size: ``B`` context transitions per task (``embedding_batch_size``).
            rng: the random generator to draw from.
            reward_kind: which stored reward to return as ``reward``.

        Returns:
            :class:`Transitions` of numpy arrays ``[M, B, ...]``.
        """
        return self.sample(task_ids, batch_size, rng, reward_kind)

    def episode_index(self, task_ids: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Pick one whole stored episode per requested task, uniformly among that task's whole episodes.

        Args:
            task_ids: ``[M]`` task ids (may repeat; independent draws).
            rng: the random generator to draw from.

        Returns:
            ``(start, length)``: ``[M]`` int64 absolute start step of each chosen episode (its first slot is
            ``start % capacity``) and ``[M]`` int64 number of valid steps.

        Raises:
            ValueError: if a requested task has no whole episode.
        """
        t = self._check_task_ids(task_ids)
        counts = self._check_nonempty(t, self.episode_counts, "whole episodes")
        serial = self._ep_first[t] + rng.integers(0, counts, dtype=np.int64)
        start = self._log[t, serial % self._log_alloc]
        length = self._view(self._ep_len)[self._rows(t, start % self.capacity)].astype(np.int64)
        return start, length

    def sample_episodes(
        self,
        task_ids: np.ndarray,
        rng: np.random.Generator,
        reward_kind: str = "dense",
        max_len: int | None = None,
    ) -> tuple[Transitions, np.ndarray]:
        """One whole stored episode per requested task, in step order, padded to a common length.

        Used for hindsight relabeling (HTR picks one episode per task slot).

        Args:
            task_ids: ``[M]`` task ids (may repeat).
            rng: the random generator to draw from.
            reward_kind: which stored reward to return as ``reward``.
            max_len: pad (and, for longer episodes, truncate to their first ``max_len`` steps) to this length;
                default: the longest chosen episode.

        Returns:
            ``(batch, mask)``: :class:`Transitions` ``[M, L, ...]`` whose padded steps are zero, and
            ``[M, L]`` bool mask of valid steps (a prefix of length ``min(episode length, L)`` per row).

        Raises:
            ValueError: if a task has no whole episode, ``reward_kind`` is unknown or ``max_len`` is not
                positive.
        """
        self._reward_array(reward_kind)
        if max_len is not None:
            max_len = _positive_int(max_len, "max_len")
        t = self._check_task_ids(task_ids)
        start, length = self.episode_index(t, rng)
        horizon = max_len if max_len is not None else int(length.max(initial=0))
        steps = np.arange(horizon, dtype=np.int64)
        mask = steps[None, :] < length[:, None]
        # Padded steps read the episode's first slot (always allocated) and are zeroed afterwards.
        slots = np.where(mask, start[:, None] + steps[None, :], start[:, None]) % self.capacity
        batch = self.gather(t, slots, reward_kind)
        pad = ~mask
        for f in ("reward", *TRANSITION_FIELDS):
            getattr(batch, f)[pad] = 0.0  # gather returned fresh copies, so this does not touch the storage
        return batch, mask

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, np.ndarray | int]:
        """Everything needed to restore the buffer exactly: numpy arrays (copies) and ints.

        Rewards are stored under ``"reward/<kind>"``.
        """
        d: dict[str, np.ndarray | int] = {k: v.copy() for k, v in self._arrays().items()}
        d.update(
            log=self._log.copy(),
            count=self._count.copy(),
            ep_head=self._ep_head.copy(),
            ep_first=self._ep_first.copy(),
            n_tasks=self.n_tasks,
            capacity=self.capacity,
            obs_dim=self.obs_dim,
            action_dim=self.action_dim,
            total_steps_added=self._total_steps_added,
        )
        return d

    def load_state_dict(self, d: dict[str, np.ndarray | int]) -> None:
        """Restore from :meth:`state_dict`. The buffer's configuration (sizes, reward kinds) must match.

        Raises:
            ValueError: on a configuration mismatch or missing/ill-shaped entries.
        """
        self._check_state_config(d)
        alloc = np.asarray(d["obs"]).shape[1]
        log_alloc = np.asarray(d["log"]).shape[1]
        if not 1 <= alloc <= self.capacity or not 1 <= log_alloc <= self.capacity:
            raise ValueError(f"state_dict slot axes ({alloc}, {log_alloc}) must lie in [1, {self.capacity}]")
        new = self._state_arrays(d, (self.n_tasks, alloc))
        self._set_arrays(new)
        self._alloc = alloc
        self._load_state_vectors(d, log_alloc)

    def _check_state_config(self, d: dict[str, np.ndarray | int]) -> None:
        for key in ("n_tasks", "capacity", "obs_dim", "action_dim"):
            if key not in d or int(d[key]) != getattr(self, key):
                mine = getattr(self, key)
                raise ValueError(f"state_dict {key}={d.get(key)!r} does not match this buffer's {mine}")
        kinds = sorted(k.removeprefix("reward/") for k in d if k.startswith("reward/"))
        if kinds != sorted(self.reward_kinds):
            raise ValueError(f"state_dict reward kinds {kinds} do not match {sorted(self.reward_kinds)}")
        required = [*self._arrays(), "log", "count", "ep_head", "ep_first", "total_steps_added"]
        missing = [k for k in required if k not in d]
        if missing:
            raise ValueError(f"state_dict is missing {missing}")

    def _state_arrays(self, d: dict[str, np.ndarray | int], lead: tuple[int, ...]) -> dict[str, np.ndarray]:
        """Copies of the storage arrays of ``d`` in this buffer's dtypes, checked to be ``[*lead, ...]``."""
        new = {}
        for k, cur in self._arrays().items():
            v = np.array(d[k], dtype=cur.dtype, copy=True)
            want = (*lead, *self._view(cur).shape[1:])
            if v.shape != want:
                raise ValueError(f"state_dict[{k!r}] has shape {v.shape}, expected {want}")
            new[k] = v
        return new

    def _load_state_vectors(self, d: dict[str, np.ndarray | int], log_alloc: int) -> None:
        vecs = {k: np.array(d[k], dtype=np.int64, copy=True) for k in ("count", "ep_head", "ep_first")}
        if any(v.shape != (self.n_tasks,) for v in vecs.values()):
            raise ValueError("state_dict count/ep_head/ep_first must have shape [n_tasks]")
        log = np.array(d["log"], dtype=np.int64, copy=True)
        if log.shape != (self.n_tasks, log_alloc):
            raise ValueError(f"state_dict['log'] has shape {log.shape}, expected {(self.n_tasks, log_alloc)}")
        self._log_alloc, self._log = log_alloc, log
        self._count, self._ep_head, self._ep_first = vecs["count"], vecs["ep_head"], vecs["ep_first"]
        self._total_steps_added = int(d["total_steps_added"])

    # ------------------------------------------------------------------ internals

    def _arrays(self) -> dict[str, np.ndarray]:
        """Every ``[n_tasks, alloc, ...]`` array by name."""
        out = dict(self._data)
        out.update({k: getattr(self, f"_{k}") for k in _INDEX_FIELDS})
        out.update({f"reward/{k}": v for k, v in self._rewards.items()})
        return out

    def _set_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        for k, v in arrays.items():
            if k.startswith("reward/"):
                self._rewards[k.removeprefix("reward/")] = v
            elif k in self._data:
                self._data[k] = v
            else:
                setattr(self, f"_{k}", v)

    def _grow_slots(self, needed: int) -> None:
        """Make the slot axis at least ``needed`` long (doubling, capped at ``capacity``)."""
        if needed <= self._alloc:
            return
        new_alloc = self._alloc
        while new_alloc < needed:
            new_alloc *= 2
        new_alloc = min(new_alloc, self.capacity)
        grown = {}
        for k, v in self._arrays().items():
            g = np.zeros((v.shape[0], new_alloc, *v.shape[2:]), v.dtype)
            g[:, : self._alloc] = v
            grown[k] = g
        self._set_arrays(grown)
        self._alloc = new_alloc

    def _first_whole_episode(self) -> np.ndarray:
        """``[n_tasks]`` serial of each task's oldest whole episode (from its oldest retained step)."""
        size = np.minimum(self._count, self.capacity)
        oldest = self._count - size  # absolute index of the oldest retained step
        slot0 = oldest % self.capacity
        at = self._rows(np.arange(self.n_tasks), slot0)  # (an empty task's row is read but not used)
        # The oldest retained step's episode is whole iff that step is its first; otherwise the next one is.
        first = self._view(self._ep_id)[at] + (self._view(self._ep_start)[at] != oldest)
        return np.where(size > 0, first, self._ep_head)

    def _grow_log(self, old_head: np.ndarray) -> None:
        """Grow the episode log ring to hold ``head - first`` entries, re-laying out surviving old entries."""
        needed = int((self._ep_head - self._ep_first).max())
        if needed <= self._log_alloc:
            return
        new_alloc = self._log_alloc
        while new_alloc < needed:
            new_alloc *= 2
        new_alloc = min(new_alloc, self.capacity)
        serial = self._ep_first[:, None] + np.arange(self._log_alloc)[None, :]  # [n_tasks, old_alloc]
        ok = serial < old_head[:, None]
        rows = np.broadcast_to(np.arange(self.n_tasks)[:, None], serial.shape)[ok]
        serial = serial[ok]
        new_log = np.zeros((self.n_tasks, new_alloc), np.int64)
        new_log[rows, serial % new_alloc] = self._log[rows, serial % self._log_alloc]
        self._log, self._log_alloc = new_log, new_alloc

    def _view(self, arr: np.ndarray) -> np.ndarray:
        """A storage array as rows ``[n_tasks * alloc, ...]`` (a view), the axis :meth:`_rows` indexes."""
        if not arr.flags.c_contiguous:  # reshape would copy, and writes through it would be lost
            raise RuntimeError("TaskReplay storage arrays must be C-contiguous")
        return arr.reshape(self.n_tasks * self._alloc, *arr.shape[2:])

    def _rows(self, task_ids: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """Storage rows of ``(task_ids, slots)`` (broadcast together), unchecked."""
        return np.asarray(task_ids, dtype=np.int64) * self._alloc + slots

    def _write_rows(self, task_ids: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """Storage rows that :meth:`add` writes ``(task_ids[k], slots[k])`` to (pairs are distinct)."""
        return self._rows(task_ids, slots)

    def _flat_index(self, task_ids: np.ndarray, slots: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
        """Row indices into the :meth:`_view` rows for ``[task_ids[:, None], slots]``."""
        slots = np.asarray(slots, dtype=np.int64)
        if slots.size and (slots.min() < 0 or slots.max() >= self._alloc):
            raise ValueError(f"slots must lie in [0, {self._alloc}), got [{slots.min()}, {slots.max()}]")
        idx = self._rows(np.asarray(task_ids, dtype=np.int64)[:, None], slots)
        return idx.ravel(), idx.shape

    def _take(self, arr: np.ndarray, flat: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        # ``take`` on the flattened task*slot axis is ~2-3x faster than 2-D fancy indexing.
        rows = self._view(arr)
        return np.take(rows, flat, axis=0).reshape(*shape, *rows.shape[1:])

    def _reward_array(self, reward_kind: str) -> np.ndarray:
        if reward_kind not in self._rewards:
            raise ValueError(f"unknown reward_kind {reward_kind!r}; stored kinds: {self.reward_kinds}")
        return self._rewards[reward_kind]

    def _check_task(self, task_id: int) -> int:
        if isinstance(task_id, bool) or not isinstance(task_id, int | np.integer):
            raise ValueError(f"task_id must be an integer, got {task_id!r}")
        if not 0 <= int(task_id) < self.n_tasks:
            raise ValueError(f"task_id {task_id} out of range [0, {self.n_tasks})")
        return int(task_id)

    def _check_task_ids(self, task_ids: np.ndarray | Sequence[int]) -> np.ndarray:
        arr = np.asarray(task_ids)
        if arr.ndim != 1:
            raise ValueError(f"task_ids must be 1-D, got shape {arr.shape}")
        if arr.size == 0:
            return arr.astype(np.int64)
        if not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"task_ids must be integers, got dtype {arr.dtype}")
        if arr.min() < 0 or arr.max() >= self.n_tasks:
            lo, hi = arr.min(), arr.max()
            raise ValueError(f"task_ids must lie in [0, {self.n_tasks}), got values in [{lo}, {hi}]")
        return arr.astype(np.int64, copy=False)

    @staticmethod
    def _check_nonempty(t: np.ndarray, counts: np.ndarray, what: str) -> np.ndarray:
        high = counts[t]
        if np.any(high == 0):
            empty = np.unique(t[high == 0])
            raise ValueError(f"cannot sample from task(s) {empty.tolist()}: no {what} stored")
        return high

    def _check_episodes(self, ep: Episodes, n: int) -> tuple[int, int]:
        """Validate shapes against ``n`` task ids; returns ``(n, L)``."""
        if ep.obs.ndim != 3 or ep.obs.shape[0] != n or ep.obs.shape[2] != self.obs_dim:
            raise ValueError(f"episodes.obs must be [n={n}, L, {self.obs_dim}], got {ep.obs.shape}")
        horizon = ep.obs.shape[1]
        trailing = {"obs": (self.obs_dim,), "action": (self.action_dim,), "scalar": ()}
        expect = {name: (n, horizon, *trailing[dim]) for name, (dim, _) in STEP_FIELDS.items()}
        expect["valid"] = (n, horizon)
        for name, shape in expect.items():
            got = np.shape(getattr(ep, name))
            if got != shape:
                raise ValueError(f"episodes.{name} must have shape {shape}, got {got}")
        missing = [k for k in self.reward_kinds if k not in ep.rewards]
        if missing:
            raise ValueError(f"episodes.rewards lacks kinds {missing} (stored kinds: {self.reward_kinds})")
        for k in self.reward_kinds:
            if np.shape(ep.rewards[k]) != (n, horizon):
                got = np.shape(ep.rewards[k])
                raise ValueError(f"episodes.rewards[{k!r}] must have shape {(n, horizon)}, got {got}")
        valid = np.asarray(ep.valid, dtype=bool)
        if n and horizon and not np.array_equal(valid, np.arange(horizon)[None, :] < valid.sum(1)[:, None]):
            raise ValueError("episodes.valid must be a prefix mask (valid steps first, then padding)")
        return n, horizon


class PooledTaskReplay(TaskReplay):
    """A :class:`TaskReplay` whose memory follows the rows actually written, for many sparsely filled tasks.

    :class:`TaskReplay` keeps every task's slots side by side, so one task that fills ``capacity`` slots makes
    every task hold ``capacity`` slots. Here the stored rows form one pool ``[rows, ...]`` that grows by doubling
    as new ``(task, slot)`` pairs are written, with a map ``[n_tasks, slots]`` from each pair to its pool row (-1:
    never written). A slot keeps its row when it is overwritten or its task is cleared, so the pool holds at most
    ``sum over tasks of min(steps written, capacity)`` rows. Episode Clustering's grid-cell buffers are the case:
    up to ``ec_max_cells`` cells of ``ec_buffer_size`` slots, of which a few fill and most hold little or nothing.
    Reads, draws and checkpoints behave as :class:`TaskReplay`'s (``tests/test_replay.py`` runs its model test on
    both); reading a slot that was never written raises instead of returning zeros.
    """

    def __init__(
        self,
        n_tasks: int,
        capacity: int,
        obs_dim: int,
        action_dim: int,
        reward_kinds: tuple[str, ...] = ("dense", "sparse"),
        initial_capacity: int = 1024,
    ) -> None:
        super().__init__(n_tasks, capacity, obs_dim, action_dim, reward_kinds, initial_capacity=1)
        self._alloc = min(_positive_int(initial_capacity, "initial_capacity"), self.capacity)
        self._slot_row = np.full((self.n_tasks, self._alloc), -1, np.int64)
        self._used = 0
        self._set_arrays({k: np.zeros((1, *v.shape[2:]), v.dtype) for k, v in self._arrays().items()})

    @property
    def pooled_rows(self) -> int:
        """Pool rows in use: the distinct ``(task, slot)`` pairs ever written."""
        return self._used

    @property
    def nbytes(self) -> int:
        return super().nbytes + int(self._slot_row.nbytes)

    def _view(self, arr: np.ndarray) -> np.ndarray:
        return arr

    def _rows(self, task_ids: np.ndarray, slots: np.ndarray) -> np.ndarray:
        return self._slot_row[task_ids, slots]

    def _write_rows(self, task_ids: np.ndarray, slots: np.ndarray) -> np.ndarray:
        rows = self._slot_row[task_ids, slots]
        new = rows < 0
        n_new = int(new.sum())
        if n_new:
            rows[new] = self._used + np.arange(n_new)
            self._slot_row[task_ids[new], slots[new]] = rows[new]
            self._used += n_new
            self._grow_pool(self._used)
        return rows

    def _flat_index(self, task_ids: np.ndarray, slots: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
        flat, shape = super()._flat_index(task_ids, slots)
        if flat.size and flat.min() < 0:
            raise ValueError("some of the requested slots were never written (a pooled buffer stores no zeros)")
        return flat, shape

    def _grow_pool(self, needed: int) -> None:
        size = next(iter(self._data.values())).shape[0]
        if needed <= size:
            return
        while size < needed:
            size *= 2
        grown = {}
        for k, v in self._arrays().items():
            g = np.zeros((size, *v.shape[1:]), v.dtype)
            g[: v.shape[0]] = v
            grown[k] = g
        self._set_arrays(grown)

    def _grow_slots(self, needed: int) -> None:
        if needed <= self._alloc:
            return
        new_alloc = self._alloc
        while new_alloc < needed:
            new_alloc *= 2
        new_alloc = min(new_alloc, self.capacity)
        grown = np.full((self.n_tasks, new_alloc), -1, np.int64)
        grown[:, : self._alloc] = self._slot_row
        self._slot_row, self._alloc = grown, new_alloc

    def state_dict(self) -> dict[str, np.ndarray | int]:
        """As :meth:`TaskReplay.state_dict`, with the pool's used rows ``[rows, ...]`` and the map ``slot_row``."""
        d = super().state_dict()
        for k in self._arrays():
            d[k] = np.asarray(d[k])[: self._used]
        d["slot_row"] = self._slot_row.copy()
        return d

    def load_state_dict(self, d: dict[str, np.ndarray | int]) -> None:
        """Restore from :meth:`state_dict` of a pooled buffer of the same configuration.

        Raises:
            ValueError: on a configuration mismatch, a dense :class:`TaskReplay` state, or ill-shaped entries.
        """
        if "slot_row" not in d:
            raise ValueError("state_dict is a TaskReplay's (no 'slot_row'): a PooledTaskReplay loads its own kind")
        self._check_state_config(d)
        slot_row = np.array(d["slot_row"], dtype=np.int64, copy=True)
        if slot_row.ndim != 2 or slot_row.shape[0] != self.n_tasks or not 1 <= slot_row.shape[1] <= self.capacity:
            raise ValueError(f"state_dict['slot_row'] has shape {slot_row.shape}, expected ({self.n_tasks}, slots)")
        used = int(np.asarray(d["obs"]).shape[0])
        written = np.sort(slot_row[slot_row >= 0])
        if slot_row.min() < -1 or not np.array_equal(written, np.arange(used)):
            raise ValueError(f"state_dict['slot_row'] must map its written slots one to one onto the {used} rows")
        log_alloc = np.asarray(d["log"]).shape[1]
        if not 1 <= log_alloc <= self.capacity:
            raise ValueError(f"state_dict log axis {log_alloc} must lie in [1, {self.capacity}]")
        new = self._state_arrays(d, (used,))
        self._set_arrays({k: v if used else np.zeros((1, *v.shape[1:]), v.dtype) for k, v in new.items()})
        self._slot_row, self._alloc, self._used = slot_row, slot_row.shape[1], used
        self._load_state_vectors(d, log_alloc)
