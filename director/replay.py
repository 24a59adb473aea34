"""Chunked sequence replay of whole episodes, bounded in steps, persisted on disk (docs/algorithm.md §9.1).

The driver calls `add(transition, worker)` once per env per step. Each worker has an
ongoing buffer of transitions that is cleared on `is_first`; when `is_last` arrives the
complete episode is stacked once into contiguous `[L, ...]` arrays and inserted. Nothing
from an unfinished episode can be sampled; a run that stops ends them (`end_unfinished`), so
that their steps are kept. Each checkpoint also writes them as they stand (`save_unfinished`),
so that a run killed without warning (SIGKILL, the OOM killer, a lost machine) keeps the steps
its checkpoint counts: `load()` ends them as `end_unfinished` would have. Episodes shorter than
the chunk length are dropped (and counted).

An episode with a NaN or inf in any float value is dropped (counted, with a warning naming the
key), so no batch ever holds one.

Memory holds the newest episodes up to `capacity` steps; older ones are evicted first in,
first out, whole, and the newest episode is always kept even if it alone exceeds capacity.

Disk: with a `directory`, every kept episode is also written once as a compressed
`<UTC timestamp>-<uuid hex>-<length>.npz`. Evicting an episode from memory does NOT delete
its file: the folder is the run's full dataset. `load()` refills memory from the newest
files on restart. Worker k's unfinished episode, as the newest checkpoint saw it, lies in
`unfinished/worker<k>-<uuid hex>.npz` until the episode ends (or `load()` ends it). The episode keeps
its uuid in the name of the file it ends in, so a `load()` after a crash between that file's write and
the removal of the unfinished copy finds the episode written and drops the copy instead of adding it twice.

`sample(B)` returns a batch-major dict `{key: [B, T, ...]}` with T = chunk: the episode is
chosen uniformly over episodes (not weighted by length), the start index uniformly over
`[-round(prio_starts*T), L - T + 1 + round(prio_ends*T))` clipped to `[0, L - T]`, and
`is_first` is True at t = 0 only.
"""

from __future__ import annotations

import datetime
import io
import logging
import pathlib
import re
import uuid
import warnings

import numpy as np

from director.checkpoint import atomic_write_bytes
from director.finite import nonfinite_keys

log = logging.getLogger(__name__)

# `<length>` at the end of an episode file name: `...-<length>.npz`.
_FILE_LENGTH = re.compile(r"-(\d+)\.npz$")
# `unfinished/worker<k>-<uuid hex>.npz` (files of older versions lack the uuid: `worker<k>.npz`).
_UNFINISHED_ID = re.compile(r"^worker\d+-([0-9a-f]{32})\.npz$")
UNFINISHED = "unfinished"  # the subfolder of the episodes in progress at the newest checkpoint

Signature = dict[str, tuple[tuple[int, ...], np.dtype]]  # key -> (shape of one step, dtype)


class Replay:
    """Whole-episode replay sampled in fixed-length chunks (algorithm.md §9.1).

    Stored per episode: every key of the transitions except `log_*` (e.g. `image` uint8
    [L, H, W, C], `reward` float32 [L], `is_first`/`is_last`/`is_terminal` bool [L], `action`
    float32 [L, A]). float64 values are stored as float32. `add_episode` takes ownership of
    the arrays it is given (a contiguous array is stored as is, not copied).
    """

    def __init__(self, directory: str | pathlib.Path | None, capacity: int, chunk: int, seed: int = 0,
                 prio_starts: float = 0.0, prio_ends: float = 1.0):
        if int(capacity) < 1:
            raise ValueError(f"replay capacity must be a positive number of steps, got {capacity}")
        if int(chunk) < 1:
            raise ValueError(f"replay chunk must be a positive number of steps, got {chunk}")
        if prio_starts < 0 or prio_ends < 0:
            raise ValueError(f"prio_starts and prio_ends must be >= 0, got {prio_starts} and {prio_ends}")
        self.directory = pathlib.Path(directory) if directory is not None else None
        self.capacity = int(capacity)
        self.chunk = int(chunk)
        # Start-index range offsets: [low, L - T + 1 + high) before clipping.
        self._start_low = -int(round(prio_starts * self.chunk))
        self._start_high = int(round(prio_ends * self.chunk))
        self._rng = np.random.default_rng(seed)
        self._episodes: list[dict[str, np.ndarray]] = []  # oldest first
        self._lengths: list[int] = []
        self._signature: Signature | None = None
        self._ongoing: dict[int, list[dict[str, np.ndarray]]] = {}
        self._ongoing_ids: dict[int, str] = {}  # worker -> uuid hex of its ongoing episode, kept in its file names
        self._last_stamp: datetime.datetime | None = None
        self.steps = 0
        self.dropped_short = 0
        self.evicted = 0
        self.corrupt_files = 0
        self.nonfinite_dropped = 0
        self.recovered_steps = 0  # steps of unfinished episodes that `load()` ended and kept
        self._own_counts: dict[str, int] | None = None  # the counts before `load_state_dict` added a checkpoint's

    # ------------------------------------------------------------------ inserting

    @property
    def episodes(self) -> int:
        return len(self._episodes)

    def __len__(self) -> int:
        return self.steps

    def add(self, transition: dict, worker: int = 0) -> None:
        """Appends one env step of `worker`; a finished episode (`is_last`) is inserted whole."""
        step = {key: _stored_value(value, copy=True) for key, value in transition.items()
                if not key.startswith("log_")}
        for flag in ("is_first", "is_last"):
            if flag not in step:
                raise KeyError(f"replay transition lacks '{flag}'; got keys {sorted(step)}")
        if bool(step["is_first"]) or worker not in self._ongoing:
            self._ongoing[worker] = []  # the ongoing buffer is cleared on is_first
            self._ongoing_ids[worker] = uuid.uuid4().hex
        buffer = self._ongoing[worker]
        if buffer and buffer[0].keys() != step.keys():
            raise ValueError(f"replay transition of worker {worker} has keys {sorted(step)} but earlier "
                           f"steps of its episode had {sorted(buffer[0])}")
        buffer.append(step)
        if bool(step["is_last"]):
            episode, episode_id = self._take_ongoing(worker)
            self._add_episode(episode, f"the episode of worker {worker}", episode_id)
            self._forget_unfinished(worker)  # after the whole episode is written: see `_end_saved_unfinished`

    def _take_ongoing(self, worker: int) -> tuple[dict[str, np.ndarray], str]:
        """Worker's ongoing buffer, removed, as one episode of contiguous `[L, ...]` arrays, and its uuid."""
        buffer = self._ongoing.pop(worker)
        episode = _stacked(buffer)
        buffer.clear()  # drop the per-step copies before the episode is kept
        return episode, self._ongoing_ids.pop(worker)

    def end_unfinished(self) -> int:
        """Inserts every worker's unfinished episode as if it ended at its newest step; returns the steps kept.

        For a run that stops: its envs start new episodes when it resumes, so the steps taken so far in
        the current ones would otherwise never reach the replay. The newest step gets `is_last` (as a time
        limit would set it; `is_terminal` stays as the env gave it). Episodes shorter than the chunk are
        dropped and counted, as in `add`.
        """
        kept = 0
        for worker in sorted(self._ongoing):
            episode, episode_id = self._take_ongoing(worker)
            episode["is_last"][-1] = True
            if self._add_episode(episode, f"the unfinished episode of worker {worker}", episode_id):
                kept += len(episode["is_last"])
            self._forget_unfinished(worker)
        return kept

    def save_unfinished(self) -> int:
        """Writes every worker's unfinished episode as it stands to `unfinished/worker<k>-<uuid>.npz` (replacing
        the one an earlier checkpoint wrote); returns the steps written. Without a `directory`: nothing.

        The episodes stay in progress here; only a `load()` after a crash ends them. One shorter than the chunk
        is not written (it could not be kept), and its worker's older file, if any, is removed.
        """
        if self.directory is None:
            return 0
        written = 0
        for worker, buffer in sorted(self._ongoing.items()):
            if len(buffer) < self.chunk:
                self._forget_unfinished(worker)
                continue
            path = self.directory / UNFINISHED / f"worker{worker}-{self._ongoing_ids[worker]}.npz"
            atomic_write_bytes(path, _compressed(_stacked(buffer)))
            self._forget_unfinished(worker, keep=path)  # an older version's `worker<k>.npz`, if any
            written += len(buffer)
        return written

    def _forget_unfinished(self, worker: int, keep: pathlib.Path | None = None) -> None:
        """Removes worker's files in `unfinished/` (but `keep`)."""
        if self.directory is None:
            return
        for path in (self.directory / UNFINISHED).glob(f"worker{worker}[.-]*npz"):
            if path != keep:
                path.unlink(missing_ok=True)

    def _end_saved_unfinished(self) -> None:
        """Ends the unfinished episodes a checkpoint wrote before the run died (`save_unfinished`): each becomes
        an episode file ended at its newest step, newer than every other, as `end_unfinished` would have
        written it, even when it is shorter than this replay's chunk (as other short files, it stays for a run
        with a smaller chunk); then its `unfinished/` file is removed. An unreadable one is skipped with a
        warning. One whose episode ended in a file of its own (the run died between writing that file and
        removing this one: the file bears the episode's uuid) is only removed."""
        folder = self.directory / UNFINISHED
        if not folder.is_dir():
            return
        for path in sorted(folder.glob("worker*.npz")):
            match = _UNFINISHED_ID.match(path.name)
            episode_id = match.group(1) if match else uuid.uuid4().hex
            if match and any(self.directory.glob(f"*-{episode_id}-*.npz")):
                path.unlink()
                continue
            try:
                with np.load(path, allow_pickle=False) as file:
                    episode = {key: file[key] for key in file.files}
                length = _episode_length(episode)
                episode["is_last"][-1] = True
            except Exception as error:  # numpy/zipfile/zlib raise many types for a damaged file
                self.corrupt_files += 1
                message = f"replay skipped the unreadable unfinished episode {path}: {type(error).__name__}: {error}"
                log.warning(message)
                warnings.warn(message, RuntimeWarning, stacklevel=3)
                path.unlink(missing_ok=True)
                continue
            if nonfinite_keys(episode):
                self.nonfinite_dropped += 1
            else:  # load() below checks it as any other file, and leaves one shorter than the chunk on the disk
                self._write(episode, length, episode_id)
                self.recovered_steps += length if length >= self.chunk else 0
            path.unlink()

    def add_episode(self, episode: dict[str, np.ndarray], what: str = "an episode") -> bool:
        """Inserts a complete episode of `[L, ...]` arrays; drops it if L < chunk or a value is not finite.
        Returns whether it was kept."""
        return self._add_episode(episode, what, uuid.uuid4().hex)

    def _add_episode(self, episode: dict[str, np.ndarray], what: str, episode_id: str) -> bool:
        """`add_episode`, its file named with `episode_id` (a uuid hex)."""
        episode = {key: _stored_value(value, copy=False) for key, value in episode.items()
                   if not key.startswith("log_")}
        length = _episode_length(episode)
        if length < self.chunk:
            self.dropped_short += 1  # shorter than the chunk -> dropped entirely
            return False
        bad = nonfinite_keys(episode)
        if bad:
            self.nonfinite_dropped += 1
            message = (f"replay dropped {what} ({length} steps): non-finite values in "
                       f"{', '.join(repr(k) for k in bad)}")
            log.warning(message)
            warnings.warn(message, RuntimeWarning, stacklevel=2)
            return False
        self._check_signature(episode, "episode")
        if self.directory is not None:
            self._write(episode, length, episode_id)
        self._insert(episode, length)
        return True

    def _insert(self, episode: dict[str, np.ndarray], length: int) -> None:
        if self._signature is None:
            self._signature = _signature_of(episode)
        self._episodes.append(episode)
        self._lengths.append(length)
        self.steps += length
        # FIFO eviction of whole episodes beyond capacity, at least one kept.
        drop = 0
        while self.steps > self.capacity and len(self._episodes) - drop > 1:
            self.steps -= self._lengths[drop]
            drop += 1
        if drop:
            del self._episodes[:drop]
            del self._lengths[:drop]
            self.evicted += drop

    def _check_signature(self, episode: dict[str, np.ndarray], what: str) -> None:
        if self._signature is None:
            return
        found = _signature_of(episode)
        if found != self._signature:
            raise ValueError(f"{what} does not match the episodes in the replay: it has "
                             f"{_describe(found)}, the replay holds {_describe(self._signature)}")

    # ------------------------------------------------------------------ sampling

    def sample(self, batch: int, out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Returns `{key: [B, T, ...]}` chunks of complete episodes.

        `out` optionally gives the arrays to fill (e.g. views of pinned memory), with the
        shapes and dtypes of a previous result; otherwise new arrays are allocated.
        """
        if not self._episodes:
            raise RuntimeError("replay holds no complete episode yet; add episodes (at least "
                               f"{self.chunk} steps long) before sampling")
        length = self.chunk
        # Episode uniform over episodes, then start uniform over the boosted range, clipped.
        choice = self._rng.integers(0, len(self._episodes), size=batch).tolist()
        lengths = np.array([self._lengths[c] for c in choice])
        starts = self._rng.integers(self._start_low, lengths - length + 1 + self._start_high)
        starts = np.clip(starts, 0, lengths - length).tolist()
        if out is None:
            out = {key: np.empty((batch, length, *shape), dtype)
                   for key, (shape, dtype) in self._signature.items()}
        copied = [(key, array) for key, array in out.items() if key != "is_first"]
        for row, (index, start) in enumerate(zip(choice, starts)):
            episode, stop = self._episodes[index], start + length
            for key, array in copied:
                array[row] = episode[key][start:stop]
        if "is_first" in out:
            out["is_first"][:] = False
            out["is_first"][:, 0] = True
        return out

    # ------------------------------------------------------------------ disk

    def _write(self, episode: dict[str, np.ndarray], length: int, episode_id: str) -> None:
        name = f"{self._timestamp()}-{episode_id}-{length}.npz"
        atomic_write_bytes(self.directory / name, _compressed(episode))

    def _timestamp(self) -> str:
        """UTC time with microseconds, strictly increasing within this process (so names sort by age)."""
        now = datetime.datetime.now(datetime.timezone.utc)
        if self._last_stamp is not None and now <= self._last_stamp:
            now = self._last_stamp + datetime.timedelta(microseconds=1)
        self._last_stamp = now
        return now.strftime("%Y%m%dT%H%M%S%f")

    def load(self) -> tuple[int, int]:
        """Reloads the newest episode files up to capacity into an empty replay; returns (episodes, steps).

        Files are taken newest first while their summed length fits the capacity (the
        newest always), which is the set FIFO eviction would have kept. Unreadable,
        truncated, mismatching or non-finite files, and files whose contents do not
        match the length in their name, are skipped with a warning and counted in
        `corrupt_files`; `.tmp` leftovers of interrupted writes are ignored. Loaded episodes are not re-written.
        First, the unfinished episodes the newest checkpoint wrote (`save_unfinished`) are ended and written
        as episode files (their steps counted in `recovered_steps`).
        """
        if self._episodes or self._ongoing:
            raise RuntimeError("Replay.load() fills an empty replay; call it before adding transitions")
        if self.directory is None or not self.directory.is_dir():
            return 0, 0
        self._end_saved_unfinished()
        paths = sorted((p for p in self.directory.glob("*.npz") if not p.name.startswith(".")),
                       key=lambda p: p.name, reverse=True)
        loaded: list[tuple[dict[str, np.ndarray], int]] = []
        total, bad = 0, []
        for path in paths:
            match = _FILE_LENGTH.search(path.name)
            if not match:
                bad.append(f"{path.name}: name does not end in -<length>.npz")
                continue
            length = int(match.group(1))
            if length < self.chunk:
                self.dropped_short += 1
                continue
            try:
                episode = self._read(path, length)
            except Exception as error:  # numpy/zipfile/zlib raise many types for a damaged file
                bad.append(f"{path.name}: {type(error).__name__}: {error}")
                continue
            if loaded and total + length > self.capacity:
                break  # read first: only a file whose contents confirm its length ends the loading
            if self._signature is None:
                self._signature = _signature_of(episode)
            loaded.append((episode, length))
            total += length
        for episode, length in reversed(loaded):  # oldest first, as they were inserted
            self._insert(episode, length)
        if bad:
            self.corrupt_files += len(bad)
            message = (f"replay skipped {len(bad)} unreadable episode file(s) in {self.directory} "
                       f"(first: {bad[0]})")
            log.warning(message)
            warnings.warn(message, RuntimeWarning, stacklevel=2)
        return len(loaded), total

    def _read(self, path: pathlib.Path, length: int) -> dict[str, np.ndarray]:
        with np.load(path, allow_pickle=False) as file:
            episode = {key: file[key] for key in file.files}
        found = _episode_length(episode)
        if found != length:
            raise ValueError(f"holds {found} steps but its name says {length}")
        self._check_signature(episode, "file")
        nonfinite = nonfinite_keys(episode)
        if nonfinite:
            raise ValueError(f"non-finite values in {', '.join(repr(k) for k in nonfinite)}")
        return episode

    # ------------------------------------------------------------------ bookkeeping

    def stats(self) -> dict[str, int]:
        return {"replay_steps": self.steps, "replay_episodes": self.episodes,
                **{name: getattr(self, name) for name in _COUNTS}}

    def state_dict(self) -> dict:
        """The sampling RNG state and the counts of `stats` (plain dicts and ints; fits
        `torch.load(weights_only=True)`)."""
        return {"rng": self._rng.bit_generator.state, "counts": {name: getattr(self, name) for name in _COUNTS}}

    def load_state_dict(self, state: dict) -> None:
        """Restores the RNG, and adds the saved counts to this process's own, so that they count over the whole
        run (a file that each `load()` skips is counted by each). A state without counts (older checkpoints)
        adds none. A second state (a fallback to an older checkpoint) replaces the first one's counts."""
        try:
            self._rng.bit_generator.state = state["rng"]
            counts = {name: int(state.get("counts", {}).get(name, 0)) for name in _COUNTS}
        except (AttributeError, KeyError, TypeError, ValueError) as error:
            raise ValueError(f"replay state must be a dict {{'rng': <numpy PCG64 state>, 'counts': {{...}}}} from "
                             f"Replay.state_dict(); got {state!r:.200} ({error})") from None
        if self._own_counts is None:  # this process's counts, before any checkpoint's were added
            self._own_counts = {name: getattr(self, name) for name in _COUNTS}
        for name, count in counts.items():
            setattr(self, name, self._own_counts[name] + count)


# What `stats` counts and a checkpoint keeps: episodes dropped as short or non-finite, evicted, files skipped.
_COUNTS = ("dropped_short", "evicted", "corrupt_files", "nonfinite_dropped")


def _stacked(steps: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One episode's steps as contiguous `[L, ...]` arrays."""
    return {key: np.stack([step[key] for step in steps]) for key in steps[0]}


def _compressed(episode: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **episode)
    return buffer.getvalue()


def _stored_value(value, copy: bool) -> np.ndarray:
    """The array kept in the replay: float64 becomes float32, other dtypes stay (images uint8)."""
    array = np.asarray(value)
    if array.dtype == np.float64:
        return array.astype(np.float32)
    if copy:
        return array.copy()
    return np.ascontiguousarray(array)


def _episode_length(episode: dict[str, np.ndarray]) -> int:
    if not episode:
        raise ValueError("episode has no keys; expected arrays [L, ...] such as image, reward, is_first")
    lengths = {key: (value.shape[0] if value.ndim else None) for key, value in episode.items()}
    if len(set(lengths.values())) != 1 or None in lengths.values():
        raise ValueError(f"episode arrays must share the leading length L; got {lengths}")
    return next(iter(lengths.values()))


def _signature_of(episode: dict[str, np.ndarray]) -> Signature:
    return {key: (value.shape[1:], value.dtype) for key, value in episode.items()}


def _describe(signature: Signature) -> str:
    return ", ".join(f"{key} {dtype}{list(shape)}" for key, (shape, dtype) in sorted(signature.items()))
