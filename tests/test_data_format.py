"""Dataset format guards: atomic shards, schema versions, foreign folders, truncated files."""

import dataclasses
import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from wnm3d_cli.data import schema
from wnm3d_cli.data.format import (
    check_schema, data_recipe_hash, manifest_for, prepare_output, read_parquet, shard_ranges,
)
from wnm3d_cli.data.shards import _single_threaded_worker, clean, shard_complete, write_shard
from wnm3d_cli.errors import UserError
from wnm3d_cli.io import atomic_write_json
from wnm3d_cli.recipe import load_recipe

SMOKE = load_recipe("smoke")


def _frames_table(n=3, kind="astar"):
    return pa.Table.from_pydict(
        {
            "episode_index": [0] * n,
            "frame_index": list(range(n)),
            "pose": [[0.0, 0.0, 0.0]] * n,
            "image": [b"x"] * n,
            "depth": [b"y"] * n,
        },
        schema=schema.frames_schema(kind),
    )


def test_shard_ranges_cover_the_tasks_with_fixed_boundaries():
    assert shard_ranges(40, 16) == [(0, 16), (16, 32), (32, 40)]
    assert shard_ranges(48, 16)[:2] == shard_ranges(40, 16)[:2]


def test_task_counts_do_not_change_the_data_recipe_hash():
    # a dataset of 800 A* tasks feeds runs that roll out a different number of DAgger tasks
    for field, value in (("tasks", 5), ("dagger_tasks", 3)):
        other = dataclasses.replace(SMOKE, data=dataclasses.replace(SMOKE.data, **{field: value}))
        assert data_recipe_hash(other) == data_recipe_hash(SMOKE)
    other = dataclasses.replace(SMOKE, data=dataclasses.replace(SMOKE.data, jpeg_quality=90))
    assert data_recipe_hash(other) != data_recipe_hash(SMOKE)


def test_a_shard_commits_with_its_episodes_table(tmp_path):
    write_shard(tmp_path, 0, {"frames": _frames_table()})
    assert not shard_complete(tmp_path, 0)
    clean(tmp_path)  # frames of a shard that never committed are removed
    assert not (tmp_path / "frames" / "shard-00000.parquet").exists()
    (tmp_path / "frames" / ".tmp-shard-00001.parquet.abc").write_bytes(b"partial")
    clean(tmp_path)
    assert list((tmp_path / "frames").iterdir()) == []


def test_encoded_frames_are_stored_uncompressed_and_without_statistics(tmp_path):
    from wnm3d_cli.data.shards import write_table

    path = tmp_path / "frames.parquet"
    write_table(path, _frames_table())
    group = pq.ParquetFile(path).metadata.row_group(0)
    columns = {group.column(i).path_in_schema: group.column(i) for i in range(group.num_columns)}
    assert set(columns) == {"episode_index", "frame_index", "pose.list.element", "image", "depth"}
    assert columns["image"].compression == "UNCOMPRESSED" and not columns["image"].is_stats_set
    assert columns["depth"].compression == "ZSTD" and not columns["depth"].is_stats_set
    for name in ("episode_index", "frame_index", "pose.list.element"):
        assert columns[name].compression == "ZSTD" and columns[name].is_stats_set
    again = tmp_path / "again.parquet"
    write_table(again, _frames_table())
    assert again.read_bytes() == path.read_bytes()


def test_a_dataset_of_another_training_task_sampler_is_refused(tmp_path):
    folder = tmp_path / "data"
    manifest = manifest_for("astar", SMOKE, 8)
    prepare_output(folder, manifest)
    older = {**manifest, "training_tasks": manifest["training_tasks"] - 1}
    atomic_write_json(folder / "meta" / "manifest.json", older)
    with pytest.raises(UserError, match="training_tasks"):
        prepare_output(folder, manifest)


def test_truncated_shard_is_a_one_line_error(tmp_path):
    path = tmp_path / "frames.parquet"
    pq.write_table(_frames_table(), path)
    path.write_bytes(path.read_bytes()[:-20])
    with pytest.raises(UserError, match="truncated or corrupt"):
        read_parquet(path)
    with pytest.raises(UserError, match="missing shard"):
        read_parquet(tmp_path / "nope.parquet")


def test_schema_version_mismatch_is_refused(tmp_path):
    table = _frames_table()
    table = table.replace_schema_metadata({b"wnm3d_schema_version": b"999"})
    with pytest.raises(UserError, match="schema version 999"):
        check_schema(table, schema.FRAMES, tmp_path / "x.parquet")
    check_schema(_frames_table(), schema.FRAMES, tmp_path / "x.parquet")


def test_output_folder_guards(tmp_path):
    manifest = manifest_for("astar", SMOKE, 40)
    prepare_output(tmp_path / "a", manifest)
    prepare_output(tmp_path / "a", manifest)  # same dataset: resumable
    with pytest.raises(UserError, match="task count"):
        prepare_output(tmp_path / "a", manifest_for("astar", SMOKE, 41))
    with pytest.raises(UserError, match="kind"):
        prepare_output(tmp_path / "a", manifest_for("dagger", SMOKE, 40))
    other = dataclasses.replace(SMOKE, sim=type(SMOKE.sim)(height=32, width=64))
    with pytest.raises(UserError, match="another recipe .*sim.height"):
        prepare_output(tmp_path / "a", manifest_for("astar", other, 40))
    foreign = tmp_path / "b"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="holds no wnm3d dataset"):
        prepare_output(foreign, manifest)
    assert (foreign / "notes.txt").read_text() == "mine"
    bad = json.loads((tmp_path / "a" / "meta" / "manifest.json").read_text())
    bad["schema_version"] = 0
    atomic_write_json(tmp_path / "a" / "meta" / "manifest.json", bad)
    with pytest.raises(UserError, match="schema version 0"):
        prepare_output(tmp_path / "a", manifest)


def _compute_threads() -> tuple[int, int]:
    import cv2
    import numba

    return numba.get_num_threads(), cv2.getNumThreads()


def test_pool_workers_compute_on_one_thread_each():
    """Collection workers share the cores: neither numba's nor OpenCV's pool may add threads that spin."""
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_single_threaded_worker) as pool:
        assert pool.submit(_compute_threads).result() == (1, 1)
