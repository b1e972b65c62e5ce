"""Values found in place from Parquet page headers (``parquet_pages``): byte-array ranges
and fixed-width lists give exactly pyarrow's values for geoprep's shards and for plain
files of every page layout they accept (one or many pages, data page v1 and v2, required
or optional columns), and None for every layout they do not handle (compression,
dictionary, nulls, empty lists, repetition, other types), so that the reader falls back
to pyarrow."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from geoprep.shards.parquet_pages import _chunk_pages, list_values, value_ranges
from geoprep.shards.reader import ShardReader
from geoprep.shards.source import resolve_shards
from tests.reader_fixtures import built_shards


def _ranges(path, column: str, values: bool = True):
    """(the mapped file, value ranges or None, pyarrow's values) of row group 0."""
    mapped = memoryview(np.frombuffer(pa.memory_map(str(path)).read_buffer(), np.uint8))
    parquet = pq.ParquetFile(path)
    j = [parquet.schema.column(i).path for i in range(len(parquet.schema))].index(column)
    group = parquet.metadata.row_group(0)
    ranges = value_ranges(mapped, group.column(j), parquet.schema.column(j), group.num_rows)
    if not values:
        return mapped, ranges, None
    table = parquet.read_row_group(0, columns=[column])
    values = table.column(0).chunk(0)
    if pa.types.is_struct(values.type):
        values = values.flatten()[0]
    return mapped, ranges, values.to_pylist()


def _values(mapped, ranges):
    data = np.frombuffer(mapped, np.uint8)
    return [data[a:b].tobytes() for a, b in ranges]


BLOBS = [bytes([i]) * (100 + 37 * i) for i in range(12)]


@pytest.mark.parametrize("codec", ["raw", "png"])
def test_shard_image_and_mask_bytes_are_pyarrows_values(tmp_path_factory, codec):
    shards = built_shards(tmp_path_factory, codec=codec,
                          resize=(80, 32) if codec == "raw" else None)
    files = [s.path for s in resolve_shards(shards, None, "parquet")]
    assert files
    for path in files:
        for column in ("image.bytes", "image_stereo.bytes", "image_prev.bytes",
                       "image_next.bytes", "mask.bytes"):
            mapped, ranges, values = _ranges(path, column)
            assert ranges is not None and _values(mapped, ranges) == values
        assert _ranges(path, "image.path")[1] is None  # zstd-compressed: pyarrow's


@pytest.mark.parametrize("options", [
    {},                                          # one page
    {"data_page_size": 300},                     # a page every value or two
    {"data_page_size": 300, "data_page_version": "2.0"},
    {"data_page_version": "2.0"},
])
@pytest.mark.parametrize("nullable", [True, False])
def test_every_accepted_page_layout_gives_pyarrows_values(tmp_path, options, nullable):
    schema = pa.schema([pa.field("blob", pa.binary(), nullable=nullable),
                        pa.field("n", pa.int32())])
    table = pa.table({"blob": BLOBS, "n": list(range(len(BLOBS)))}, schema=schema)
    pq.write_table(table, tmp_path / "t.parquet", compression="none", use_dictionary=False,
                   **options)
    mapped, ranges, values = _ranges(tmp_path / "t.parquet", "blob")
    assert ranges is not None and _values(mapped, ranges) == values == BLOBS


@pytest.mark.parametrize("case", ["compressed", "dictionary", "null", "list", "int"])
def test_layouts_it_does_not_handle_give_none(tmp_path, case):
    blobs = list(BLOBS)
    kind, column = pa.binary(), "blob"
    options = {"compression": "none", "use_dictionary": False}
    if case == "compressed":
        options["compression"] = "zstd"
    elif case == "dictionary":
        options["use_dictionary"] = True
        blobs = [BLOBS[0]] * len(BLOBS)
    elif case == "null":
        blobs[3] = None
    elif case == "list":
        blobs, kind, column = [[b] for b in BLOBS], pa.list_(pa.binary()), "blob.list.element"
    else:
        blobs, kind = list(range(len(BLOBS))), pa.int64()
    pq.write_table(pa.table({"blob": pa.array(blobs, kind)}), tmp_path / "t.parquet",
                   **options)
    assert _ranges(tmp_path / "t.parquet", column)[1] is None


def test_a_damaged_page_header_gives_none_not_a_wrong_value(tmp_path):
    pq.write_table(pa.table({"blob": BLOBS}), tmp_path / "t.parquet", compression="none",
                   use_dictionary=False)
    mapped, ranges, _ = _ranges(tmp_path / "t.parquet", "blob")
    data = bytearray(np.frombuffer(mapped, np.uint8).tobytes())
    first = ranges[0][0] - 4
    data[first:first + 4] = (10 ** 6).to_bytes(4, "little")  # the first value's length
    (tmp_path / "t.parquet").write_bytes(bytes(data))
    assert _ranges(tmp_path / "t.parquet", "blob", values=False)[1] is None


def test_the_reader_falls_back_to_pyarrow_where_pages_are_not_in_place(tmp_path_factory):
    """Blocks of the decoder's fields equal the records' values (read by pyarrow), and a
    shard read through a non-mapped stream gives the same blocks."""
    shards = built_shards(tmp_path_factory, codec="raw", resize=(80, 32))
    shard = resolve_shards(shards, None, "parquet")[0]
    fields = ("frame", "image", "mask", "depth_index", "depth_value")
    with ShardReader(shard) as reader:
        in_place = list(reader.blocks(1, None, fields))
        records = list(reader.iter_records(1))
        reader._mapped = None  # as for a remote file: pyarrow reads every column
        through_arrow = list(reader.blocks(1, None, fields))
    rows = [(f, i["bytes"].tobytes(), m["bytes"].tobytes())
            for block in in_place for f, i, m in zip(*(block[k] for k in fields[:3]))]
    assert rows == [(r["frame"], r["image"]["bytes"], r["mask"]["bytes"]) for r in records]
    assert rows == [(f, i["bytes"].tobytes(), m["bytes"].tobytes())
                    for block in through_arrow for f, i, m in zip(*(block[k] for k in fields[:3]))]
    for name in ("depth_index", "depth_value"):
        for arrays in ([v for b in in_place for v in b[name]],
                       [v for b in through_arrow for v in b[name]]):
            assert len(arrays) == len(records)
            for got, record in zip(arrays, records):
                assert got.dtype == record[name].dtype and np.array_equal(got, record[name])


def _lists(path, column: str):
    """(list_values of row group 0 as per-row arrays or None, pyarrow's rows)."""
    mapped = memoryview(np.frombuffer(pa.memory_map(str(path)).read_buffer(), np.uint8))
    parquet = pq.ParquetFile(path)
    j = [parquet.schema.column(i).path for i in range(len(parquet.schema))].index(column)
    group = parquet.metadata.row_group(0)
    found = list_values(mapped, group.column(j), parquet.schema.column(j), group.num_rows)
    rows = parquet.read_row_group(0, columns=[column.split(".")[0]]).column(0).to_pylist()
    return None if found is None else [v.tolist() for v in found], rows


def test_shard_depth_lists_are_pyarrows_values(tmp_path_factory):
    shards = built_shards(tmp_path_factory)
    for shard in resolve_shards(shards, None, "parquet"):
        for column in ("depth_index.list.element", "depth_value.list.element"):
            got, rows = _lists(shard.path, column)
            assert got is not None and got == rows


LISTS = [list(range(i * 7, i * 7 + 50 + 31 * i)) for i in range(9)]


@pytest.mark.parametrize("options", [
    {},                                          # one page
    {"data_page_size": 200},                     # rows across pages
    {"data_page_size": 200, "data_page_version": "2.0"},
    {"data_page_version": "2.0"},
])
@pytest.mark.parametrize("kind", [pa.uint16(), pa.uint32(), pa.int64(), pa.float64()])
def test_every_accepted_list_layout_gives_pyarrows_values(tmp_path, options, kind):
    table = pa.table({"v": pa.array(LISTS, pa.list_(kind)), "n": list(range(len(LISTS)))})
    pq.write_table(table, tmp_path / "t.parquet", compression="none", use_dictionary=False,
                   **options)
    got, rows = _lists(tmp_path / "t.parquet", "v.list.element")
    assert got is not None and got == rows == table.column("v").to_pylist()


@pytest.mark.parametrize("case", ["compressed", "empty", "null", "null value", "delta"])
def test_list_layouts_it_does_not_handle_give_none(tmp_path, case):
    lists = [list(row) for row in LISTS]
    options = {"compression": "none", "use_dictionary": False}
    if case == "compressed":
        options["compression"] = "zstd"
    elif case == "empty":
        lists[2] = []
    elif case == "null":
        lists[2] = None
    elif case == "null value":
        lists[2][3] = None
    else:
        options["column_encoding"] = {"v.list.element": "DELTA_BINARY_PACKED"}
    pq.write_table(pa.table({"v": pa.array(lists, pa.list_(pa.int32()))}),
                   tmp_path / "t.parquet", **options)
    assert _lists(tmp_path / "t.parquet", "v.list.element")[0] is None


def test_a_damaged_list_page_gives_none_not_wrong_values(tmp_path):
    path = tmp_path / "t.parquet"
    pq.write_table(pa.table({"v": pa.array(LISTS, pa.list_(pa.uint32()))}), path,
                   compression="none", use_dictionary=False)
    parquet = pq.ParquetFile(path)
    mapped = memoryview(np.frombuffer(pa.memory_map(str(path)).read_buffer(), np.uint8))
    _, body, _ = _chunk_pages(mapped, parquet.metadata.row_group(0).column(0))[0]
    data = bytearray(path.read_bytes())
    data[body:body + 4] = (10 ** 6).to_bytes(4, "little")  # the repetition levels' length
    path.write_bytes(bytes(data))
    damaged = memoryview(np.frombuffer(pa.memory_map(str(path)).read_buffer(), np.uint8))
    group = pq.ParquetFile(path).metadata.row_group(0)
    assert list_values(damaged, group.column(0), parquet.schema.column(0), len(LISTS)) is None
