"""Restartable, worker-independent shard production shared by every collecting command.

A shard is produced by a pure function of (recipe, task range) and written table by table under
temporary names; the `episodes` table is renamed into place last and marks the shard complete.
A rerun removes temporaries, skips complete shards and redoes the rest, so a run killed at any
moment and rerun gives the same bytes as an uninterrupted one, whatever `--workers` was.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import re
import shutil
import signal
import sys
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from ..io import TMP_MARK, atomic_path
from .format import TABLES, shard_name

COMMIT_TABLE = "episodes"
# Rows per Parquet row group where a table is read row by row: a chunk row carries 32 encoded
# frames, and a reader decodes a whole row group to reach one row (other tables: one group).
ROW_GROUP_ROWS = {"chunks": 8}


@dataclass(frozen=True)
class ShardJob:
    index: int
    start: int
    stop: int


# Columns of encoded frames (JPEG/PNG bytes): zstd finds nothing in them but the repeated JPEG
# headers, and costs a quarter of the writing at 160x320, so they are stored as they are. Neither
# they nor the raw depth get min/max statistics, which no reader can use.
ENCODED_COLUMNS = frozenset({"image", "future_images"})
OPAQUE_COLUMNS = ENCODED_COLUMNS | {"depth"}


def _leaf_paths(field: pa.Field, prefix: str = "") -> list[str]:
    """Parquet column paths of an Arrow field (a list's values sit under `<name>.list.element`)."""
    path = prefix + field.name
    if pa.types.is_list(field.type) or pa.types.is_fixed_size_list(field.type) or pa.types.is_large_list(field.type):
        return _leaf_paths(field.type.value_field.with_name("element"), path + ".list.")
    if pa.types.is_struct(field.type):
        return [leaf for child in field.type for leaf in _leaf_paths(child, path + ".")]
    return [path]


def write_table(path: Path, table: pa.Table, row_group_size: int | None = None) -> None:
    """Deterministic Parquet bytes: fixed compression, no wall-clock metadata, one row group per table
    unless `row_group_size` says otherwise."""
    compression, statistics = {}, []
    for field in table.schema:
        for leaf in _leaf_paths(field):
            compression[leaf] = "none" if field.name in ENCODED_COLUMNS else "zstd"
            if field.name not in OPAQUE_COLUMNS:
                statistics.append(leaf)
    with atomic_path(path) as tmp:
        pq.write_table(
            table,
            tmp,
            compression=compression,
            compression_level={leaf: 1 for leaf, codec in compression.items() if codec == "zstd"},
            use_dictionary=["scene_id", "map_hash", "instruction", "episode_id"],
            write_statistics=statistics,
            row_group_size=max(1, row_group_size or table.num_rows),
            store_schema=True,
        )


def shard_complete(folder: Path, index: int) -> bool:
    return (folder / COMMIT_TABLE / shard_name(index)).exists()


def write_shard(folder: Path, index: int, tables: dict[str, pa.Table]) -> None:
    for name in sorted(tables, key=lambda n: n == COMMIT_TABLE):
        if name not in TABLES:
            raise ValueError(f"unknown shard table {name!r}")
        write_table(folder / name / shard_name(index), tables[name], ROW_GROUP_ROWS.get(name))


_SHARD_FILE = re.compile(r"^(?:\.tmp-)?shard-(\d+)\.parquet")


def clean(folder: Path, mine: Callable[[int], bool] | None = None) -> None:
    """Remove what a killed run left: temporaries, and tables of shards that never committed.

    With `mine` (a shard selection), only the leftovers of those shards: the other shard sets'
    processes may be writing theirs into the same folder at this moment."""
    for name in TABLES:
        sub = folder / name
        if not sub.is_dir():
            continue
        for entry in sub.iterdir():
            match = _SHARD_FILE.match(entry.name)
            if mine is not None and (match is None or not mine(int(match.group(1)))):
                continue
            if entry.name.startswith(TMP_MARK):
                if entry.is_dir():
                    shutil.rmtree(entry, ignore_errors=True)
                else:
                    entry.unlink(missing_ok=True)
            elif name != COMMIT_TABLE and match and not (folder / COMMIT_TABLE / entry.name).exists():
                entry.unlink()


def pending_jobs(folder: Path, ranges: list[tuple[int, int]], mine: Callable[[int], bool]) -> list[ShardJob]:
    return [
        ShardJob(i, a, b) for i, (a, b) in enumerate(ranges) if mine(i) and not shard_complete(folder, i)
    ]


def _run_job(produce: Callable[[ShardJob], dict[str, pa.Table]], folder: Path, job: ShardJob) -> ShardJob:
    write_shard(folder, job.index, produce(job))
    return job


def _write_job(folder: Path, job: ShardJob, tables: dict[str, pa.Table]) -> ShardJob:
    write_shard(folder, job.index, tables)
    return job


def _run_in_process(produce: Callable[[ShardJob], dict[str, pa.Table]], folder: Path, jobs: list[ShardJob],
                    on_done: Callable[[ShardJob], None]) -> None:
    """Shard k is compressed, written and fsynced on a helper thread while shard k + 1 is produced.

    Parquet encoding releases the GIL and fsync waits on the disk, so this hides most of the
    writing; at most two shards' tables are held. A shard still commits only once fully written.
    """
    if len(jobs) <= 1:
        for job in jobs:
            on_done(_run_job(produce, folder, job))
        return
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="wnm3d-write") as writer:
        pending = None
        for job in jobs:
            tables = produce(job)
            if pending is not None:
                on_done(pending.result())
            pending = writer.submit(_write_job, folder, job, tables)
            del tables
        on_done(pending.result())


def _single_threaded_worker() -> None:
    """Pool workers share the machine's cores: one compute thread each, or OpenMP spin-waits thrash.

    Runs first in a freshly spawned worker, before torch is imported, so the OpenMP setting holds.
    """
    os.environ["OMP_NUM_THREADS"] = "1"
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the pool
    import cv2
    import numba

    numba.set_num_threads(1)
    cv2.setNumThreads(1)  # OpenCV's own pool: its idle threads spin after every cvtColor
    _die_with_parent()


def _die_with_parent() -> None:
    """On Linux, have the kernel kill this worker when its parent dies (a SIGKILLed run leaves no workers)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run_jobs(
    produce: Callable[[ShardJob], dict[str, pa.Table]],
    folder: Path,
    jobs: Iterable[ShardJob],
    workers: int,
    on_done: Callable[[ShardJob], None] = lambda job: None,
) -> None:
    """Produce and write `jobs`, in this process (workers <= 1) or a spawn-started process pool."""
    jobs = list(jobs)
    if workers <= 1 or len(jobs) <= 1:
        _run_in_process(produce, folder, jobs, on_done)
        return
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=_single_threaded_worker)
    futures = []
    try:
        with _sigint_ignored():  # the workers start (on submit) ignoring SIGINT, which a terminal sends them too
            futures = [pool.submit(_run_job, produce, folder, job) for job in jobs]
        for future in as_completed(futures):
            on_done(future.result())
    except BaseException:  # Ctrl-C, SIGTERM or a failed shard: stop now, not after the queued shards
        _stop_pool(pool, futures)
        raise
    pool.shutdown(wait=True)


@contextlib.contextmanager
def _sigint_ignored():
    """SIGINT ignored for the block, in the main thread only (spawned children inherit SIG_IGN)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _stop_pool(pool: ProcessPoolExecutor, futures: list) -> None:
    """Cancel what has not started and terminate the workers (a shard in flight is left as a
    temporary, which the next run removes and redoes): the pool is gone within a second."""
    for future in futures:
        future.cancel()
    processes = list((pool._processes or {}).values())  # noqa: SLF001 (no public terminate before 3.14)
    for process in processes:
        if process.is_alive():
            process.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.join(timeout=1.0)
        if process.is_alive():
            process.kill()


def all_complete(folder: Path, ranges: list[tuple[int, int]]) -> bool:
    return all(shard_complete(folder, i) for i in range(len(ranges)))
