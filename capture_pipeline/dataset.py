"""The torch Dataset over the training shards (:mod:`capture_pipeline.exchange.shards`).

``WindowDataset(url)`` reads the shards of a folder (a local path, or any fsspec URL:
``s3://bucket/prefix`` with the ``s3`` extra installed) through its ``index.json`` and yields
one dict a window:

- ``key`` (str), ``meta`` (the window's JSON member: frames, fps, audio sample range, ...);
- ``audio``: float32 ``(n,)`` the samples of the window's T = prev + window frames
  (n differs between windows by a sample: see ``audio_bounds``);
- ``audio_frame_starts``: int64 ``(T + 1,)`` each frame's first sample within ``audio``
  (the last entry is n);
- ``offsets`` float32 ``(T, V, 3)`` mm, ``motion`` float32 ``(T, S, S, 3)`` mm, ``textures``
  uint8 ``(T, R, R, 3)``: those the shards hold and ``fields`` asks for.

Splitting: the consumers are the ``world_size`` ranks times each rank's DataLoader workers
(``torch.utils.data.get_worker_info``; rank and world size from the arguments, else from
``torch.distributed`` when it is initialised, else 0 and 1).  Each epoch the shards are put
in a seeded order (``numpy.random.default_rng([seed, epoch])``); with at least as many
shards as consumers, consumer c reads shards c, c + C, c + 2C, ... of that order; with fewer,
the samples of that order are cut into C contiguous runs (read from their byte offsets in
the index), so that either way every sample is read exactly once per epoch across all ranks
and workers.  Consumers may get different numbers of samples (whole shards differ, runs by
one): a distributed trainer that needs equal step counts per rank must allow for it.
Within a consumer a shuffle buffer of ``shuffle_buffer`` samples (raw bytes, decoded when
yielded) mixes the order, seeded by ``[seed, epoch, consumer, consumers]``: the same seed,
epoch, world size and worker count give the same order.  Call :meth:`set_epoch` before
each epoch's iterator is made (DataLoader workers that persist across epochs keep the epoch
they started with).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from capture_pipeline.errors import ConfigError, InputError
from capture_pipeline.exchange.shards import FIELDS, INDEX_NAME, decode_window, iter_samples, read_index


class WindowDataset(IterableDataset):
    """Windows from the shards under ``url`` (module docstring).

    ``fields``: the payloads to decode (default: all a window holds); ``shuffle_buffer``:
    samples held to shuffle within a consumer (0: the shards' order); ``shuffle_shards``:
    put the shards in a seeded order each epoch; ``storage_options``: for fsspec (e.g.
    ``{"endpoint_url": ...}`` for s3fs)."""

    def __init__(self, url: str | os.PathLike, *, seed: int = 0, epoch: int = 0, shuffle_buffer: int = 0,
                 shuffle_shards: bool = True, fields: Iterable[str] | None = None, rank: int | None = None,
                 world_size: int | None = None, storage_options: dict | None = None):
        super().__init__()
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"seed: expected an integer >= 0, got {seed!r}")
        self.url = os.fspath(url).rstrip("/")
        self.seed, self.epoch = int(seed), int(epoch)
        if shuffle_buffer < 0:
            raise ConfigError(f"shuffle_buffer: expected >= 0, got {shuffle_buffer}")
        self.shuffle_buffer = int(shuffle_buffer)
        self.shuffle_shards = bool(shuffle_shards)
        self.fields = None if fields is None else tuple(fields)
        for f in self.fields or ():
            if f not in FIELDS:
                raise ConfigError(f"fields: unknown field {f!r}, expected some of {FIELDS}")
        if (rank is None) != (world_size is None):
            raise ConfigError("rank and world_size: give both or neither")
        if world_size is not None and not (world_size >= 1 and 0 <= rank < world_size):
            raise ConfigError(f"rank {rank}, world_size {world_size}: expected 0 <= rank < world_size")
        self.rank, self.world_size = rank, world_size
        self.storage_options = dict(storage_options or {})
        self._fs = None
        self._fs_pid = None
        self.index = read_index(self._read(INDEX_NAME), f"{self.url}/{INDEX_NAME}")
        self.shards = sorted(self.index["shards"])

    # -------------------------------------------------------------- storage
    def _filesystem(self):
        if self._fs is None or self._fs_pid != os.getpid():  # a DataLoader worker makes its own
            import fsspec

            self._fs, self._root = fsspec.core.url_to_fs(self.url, **self.storage_options)
            self._fs_pid = os.getpid()
        return self._fs, self._root.rstrip("/")

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_fs"] = state["_fs_pid"] = None
        return state

    def _read(self, name: str) -> bytes:
        fs, root = self._filesystem()
        try:
            return fs.cat_file(f"{root}/{name}")
        except FileNotFoundError:
            raise InputError(f"{self.url}/{name}: not found (a shard folder holds {INDEX_NAME} "
                             f"and the shards it names)") from None

    # -------------------------------------------------------------- splitting
    def set_epoch(self, epoch: int) -> None:
        """The epoch whose shard order and shuffle the next iterator uses."""
        self.epoch = int(epoch)

    @property
    def num_samples(self) -> int:
        """Windows in all shards (one epoch across every rank and worker)."""
        return int(self.index["samples"])

    def rank_count(self, rank: int, world_size: int, num_workers: int) -> int:
        """Windows rank ``rank`` of ``world_size`` reads this epoch with ``num_workers``
        DataLoader workers (0: in-process): ranks' counts can differ (module docstring),
        so a trainer needing equal steps per rank can take the minimum over ranks."""
        nw = max(int(num_workers), 1)
        return sum(n for w in range(nw) for _, _, n in self.assignment(rank * nw + w, world_size * nw))

    def _world(self) -> tuple[int, int]:
        if self.world_size is not None:
            return self.rank, self.world_size
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            return dist.get_rank(), dist.get_world_size()
        return 0, 1

    def consumer(self) -> tuple[int, int]:
        """``(c, C)``: this process's consumer number and the number of consumers."""
        rank, world = self._world()
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        return rank * nw + wid, world * nw

    def assignment(self, consumer: int, consumers: int) -> list[tuple[str, int, int]]:
        """What consumer ``consumer`` of ``consumers`` reads this epoch: ``(shard, first
        sample, number of samples)`` runs, in reading order."""
        names = list(self.shards)
        if self.shuffle_shards:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(len(names))
            names = [names[i] for i in order]
        counts = [len(self.index["shards"][n]["keys"]) for n in names]
        if len(names) >= consumers:
            return [(n, 0, k) for n, k in zip(names[consumer::consumers], counts[consumer::consumers]) if k]
        total = sum(counts)
        lo, hi = consumer * total // consumers, (consumer + 1) * total // consumers
        runs, pos = [], 0
        for n, k in zip(names, counts):
            a, b = max(lo, pos), min(hi, pos + k)
            if a < b:
                runs.append((n, a - pos, b - a))
            pos += k
        return runs

    # -------------------------------------------------------------- reading
    def _raw(self, runs: list[tuple[str, int, int]]) -> Iterator[tuple[str, str, dict]]:
        fs, root = self._filesystem()
        for name, first, n in runs:
            entry = self.index["shards"][name]
            where = f"{self.url}/{name}"
            keys = entry["keys"][first:first + n]
            limit = sum(entry["sample_bytes"][first:first + n])
            try:
                f = fs.open(f"{root}/{name}", "rb")
            except FileNotFoundError:
                raise InputError(f"{where}: not found ({INDEX_NAME} names it)") from None
            with f:
                f.seek(entry["offsets"][first])
                got = 0
                for key, members in iter_samples(f, where, limit):
                    if got >= n or key != keys[got]:
                        raise InputError(f"{where}: sample {got + first} is {key!r}, "
                                         f"{INDEX_NAME} expects {keys[got] if got < n else 'no more'!r}")
                    got += 1
                    yield where, key, members
                if got < n:
                    raise InputError(f"{where}: {got + first} samples, {INDEX_NAME} lists {first + n}")

    def _decode(self, where: str, members: dict) -> dict:
        d = decode_window(members, self.fields, where)
        out = {"key": d["key"], "meta": d["meta"],
               "audio_frame_starts": torch.tensor(d["meta"]["audio_frame_starts"], dtype=torch.int64)}
        for f in FIELDS:
            if f in d:
                out[f] = torch.from_numpy(d[f])
        return out

    def __iter__(self) -> Iterator[dict]:
        c, n = self.consumer()
        rng = np.random.default_rng([self.seed, self.epoch, c, n])
        buf: list[tuple[str, dict]] = []
        for where, _key, members in self._raw(self.assignment(c, n)):
            if len(buf) < self.shuffle_buffer:
                buf.append((where, members))
                continue
            if not buf:
                yield self._decode(where, members)
                continue
            j = int(rng.integers(len(buf)))
            out, buf[j] = buf[j], (where, members)
            yield self._decode(*out)
        for j in rng.permutation(len(buf)):
            yield self._decode(*buf[j])


def collate_windows(batch: list[dict]) -> dict:
    """A DataLoader ``collate_fn``: the fields stacked into ``(B, ...)`` tensors, audio
    zero-padded at the end to the longest window's ``(B, n_max)`` with ``audio_lengths``
    ``(B,)`` int64 (windows of equal frames differ by a sample), ``key`` and ``meta`` as
    lists.  Windows of different frame counts or shapes cannot share a batch."""
    out = {"key": [b["key"] for b in batch], "meta": [b["meta"] for b in batch]}
    lengths = torch.tensor([len(b["audio"]) for b in batch], dtype=torch.int64) if "audio" in batch[0] else None
    for f in ("audio_frame_starts", *FIELDS):
        if f not in batch[0]:
            continue
        shapes = {tuple(b[f].shape) for b in batch}
        if f == "audio":
            a = torch.zeros((len(batch), int(lengths.max())), dtype=batch[0][f].dtype)
            for i, b in enumerate(batch):
                a[i, :len(b[f])] = b[f]
            out[f], out["audio_lengths"] = a, lengths
        elif len(shapes) > 1:
            raise InputError(f"collate_windows: {f}: windows of shapes {sorted(shapes)} cannot share a batch "
                             f"(keys {out['key'][0]} ...)")
        else:
            out[f] = torch.stack([b[f] for b in batch])
    return out
