"""Where a Parquet column chunk of uncompressed, plain-encoded byte arrays keeps each
value, found from its page headers: the values as read-only uint8 views of the
memory-mapped file, without decoding the pages.

pyarrow's reader copies every value of a binary column into a new buffer: for a shard's
raw images, the bulk of a record (~1.5 MB of 640x192 images), the one copy between the
page cache and the batch that the reader does not need. The image and mask bytes
columns of geoprep's shards are written uncompressed and PLAIN (``formats.py``), so each
value lies in the file as a 4-byte length and its bytes; this module walks the pages of
one column chunk (Thrift compact protocol page headers, RLE definition levels) and
returns those byte ranges. :func:`list_values` does the same for an uncompressed, PLAIN
list of fixed-width numbers (the sparse depth columns): the values as one view, and each
row's bounds from the repetition levels, so that a batch needs only its rows of a block
and not a decode of all of them. Anything else - compression, another encoding, a
dictionary, a null value or empty list, a page it does not know - gives None, and the
caller reads the column through pyarrow as before. The files stay plain Parquet; only
how geoprep reads them changes.

Spec: https://github.com/apache/parquet-format (``parquet.thrift``, ``Encodings.md``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow.parquet as pq

DATA_PAGE, INDEX_PAGE, DATA_PAGE_V2 = 0, 1, 3
"""Parquet ``PageType`` values (a dictionary page, 2, never comes: no dictionary)."""
PLAIN, RLE = 0, 3
"""Parquet ``Encoding`` values."""


def _varint(data: memoryview, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _zigzag(value: int) -> int:
    return (value >> 1) ^ -(value & 1)


def _read(data: memoryview, pos: int, kind: int) -> tuple[Any, int]:
    """One Thrift compact-protocol value of type ``kind`` at ``pos``: (value, next
    position); structs as {field id: value}, lists as lists, binary as bytes."""
    if kind in (1, 2):  # a boolean field: the value is its type
        return kind == 1, pos
    if kind == 3:
        return data[pos], pos + 1
    if kind in (4, 5, 6):
        value, pos = _varint(data, pos)
        return _zigzag(value), pos
    if kind == 7:
        return None, pos + 8
    if kind == 8:
        size, pos = _varint(data, pos)
        return bytes(data[pos:pos + size]), pos + size
    if kind in (9, 10):  # list, set
        size, element = data[pos] >> 4, data[pos] & 15
        pos += 1
        if size == 15:
            size, pos = _varint(data, pos)
        items = []
        for _ in range(size):
            if element in (1, 2):  # booleans in a list are a byte each
                items.append(data[pos] == 1)
                pos += 1
            else:
                item, pos = _read(data, pos, element)
                items.append(item)
        return items, pos
    if kind == 11:  # map: only skipped
        size, pos = _varint(data, pos)
        if size:
            types = data[pos]
            pos += 1
            for _ in range(size):
                for part in (types >> 4, types & 15):
                    pos = pos + 1 if part in (1, 2) else _read(data, pos, part)[1]
        return None, pos
    if kind == 12:
        fields: dict[int, Any] = {}
        last = 0
        while (header := data[pos]) != 0:
            pos += 1
            delta, field_kind = header >> 4, header & 15
            if delta:
                last += delta
            else:
                raw, pos = _varint(data, pos)
                last = _zigzag(raw)
            fields[last], pos = _read(data, pos, field_kind)
        return fields, pos + 1
    raise ValueError(f"Thrift compact type {kind}")


def _level_positions(data: memoryview, pos: int, end: int, count: int, width: int,
                     level: int, equal: bool = True) -> np.ndarray | None:
    """(k,) int64 ascending: the positions among the ``count`` levels of ``width`` bits
    of the RLE / bit-packed hybrid run in ``data[pos:end]`` whose level equals
    ``level`` (``equal``) or differs from it; None if the run holds fewer levels. One
    step per run, nothing per level: a list column's repetition levels are a run of
    1s a row with the row's 0 among 8 bit-packed ones."""
    found = []
    seen = 0
    while seen < count and pos < end:
        header, pos = _varint(data, pos)
        if header & 1 == 0:  # a run of one value
            size, run = (width + 7) // 8, min(header >> 1, count - seen)
            if (int.from_bytes(data[pos:pos + size], "little") == level) == equal:
                found.append(np.arange(seen, seen + run))
            seen, pos = seen + run, pos + size
        else:  # groups of 8 bit-packed values
            nbytes = (header >> 1) * width
            bits = np.unpackbits(np.frombuffer(data[pos:pos + nbytes], np.uint8),
                                 bitorder="little").reshape(-1, width)
            values = (bits @ (1 << np.arange(width)))[:count - seen]
            found.append(np.flatnonzero((values == level) == equal) + seen)
            seen, pos = seen + len(values), pos + nbytes
    if seen < count:
        return None
    return np.concatenate(found) if found else np.zeros(0, np.int64)


def _all_levels(data: memoryview, pos: int, end: int, count: int, width: int, level: int
                ) -> bool:
    """Whether the RLE / bit-packed hybrid run in ``data[pos:end]`` holds ``count``
    levels of ``width`` bits, each equal to ``level``."""
    other = _level_positions(data, pos, end, count, width, level, equal=False)
    return other is not None and len(other) == 0


def _page_values(data: memoryview, body: int, end: int, count: int, max_level: int,
                 levels: int | None) -> list[tuple[int, int]] | None:
    """(start, stop) of the ``count`` values of a page whose body spans ``body:end``;
    ``levels``: the definition levels' length (v2 pages), None: prefixed (v1)."""
    if max_level:
        if levels is None:
            levels, body = int.from_bytes(data[body:body + 4], "little"), body + 4
        if not _all_levels(data, body, body + levels, count, max_level.bit_length(),
                           max_level):
            return None
        body += levels
    out = []
    for _ in range(count):
        size = int.from_bytes(data[body:body + 4], "little")
        out.append((body + 4, body + 4 + size))
        body += 4 + size
    return out if body == end else None


PLAIN_WIDTHS = {"INT32": 4, "INT64": 8, "FLOAT": 4, "DOUBLE": 8}
"""Bytes a value of each fixed-width physical type takes in a PLAIN page."""


def _chunk_pages(data: memoryview, chunk: pq.ColumnChunkMetaData
                 ) -> list[tuple[dict, int, int]] | None:
    """(header, body start, body end) of each data page of an uncompressed column chunk
    without dictionary, or None if another kind of page comes."""
    pos, end = chunk.data_page_offset, chunk.data_page_offset + chunk.total_compressed_size
    pages = []
    while pos < end:
        header, pos = _read(data, pos, 12)
        kind, size = header.get(1), header.get(3, 0)
        if kind not in (DATA_PAGE, DATA_PAGE_V2, INDEX_PAGE):
            return None
        if kind != INDEX_PAGE:
            pages.append((header, pos, pos + size))
        pos += size
    return pages if pos == end else None


def value_ranges(data: memoryview, chunk: pq.ColumnChunkMetaData, column: pq.ColumnSchema,
                 rows: int) -> list[tuple[int, int]] | None:
    """(start, stop) byte offsets in the file ``data`` of each of the ``rows`` values of
    the column chunk ``chunk`` (of schema column ``column``), if it is an uncompressed
    PLAIN byte-array chunk without nulls, repetition or dictionary; else None."""
    if (chunk.compression != "UNCOMPRESSED" or chunk.physical_type != "BYTE_ARRAY"
            or column.max_repetition_level or chunk.dictionary_page_offset is not None
            or not set(chunk.encodings) <= {"PLAIN", "RLE"}):
        return None
    out: list[tuple[int, int]] = []
    try:
        pages = _chunk_pages(data, chunk)
        for header, body, end in pages or ():
            if header[1] == DATA_PAGE and 5 in header:
                page = header[5]
                if page.get(2) != PLAIN or (column.max_definition_level and page.get(3) != RLE):
                    return None
                values = _page_values(data, body, end, page[1], column.max_definition_level,
                                      None)
            elif header[1] == DATA_PAGE_V2 and 8 in header:
                page = header[8]
                if page.get(4) != PLAIN or page.get(2, 0) or page.get(6, 0):
                    return None
                values = _page_values(data, body, end, page[1], column.max_definition_level,
                                      page.get(5, 0))
            else:
                return None
            if values is None:
                return None
            out.extend(values)
    except (IndexError, ValueError, KeyError, AttributeError):
        return None
    return out if pages is not None and len(out) == rows else None


def list_values(data: memoryview, chunk: pq.ColumnChunkMetaData, column: pq.ColumnSchema,
                rows: int) -> list[np.ndarray] | None:
    """The values of each of the ``rows`` rows of the column chunk ``chunk`` of a list of
    fixed-width numbers (schema column ``column``) in the file ``data``: (n_i,) read-only
    views of the file (a copy only for a row split across two pages) in the PLAIN
    physical type (int32 for Parquet INT32, also for Arrow's uint16 / uint32). None
    unless the chunk is uncompressed PLAIN, one level of repetition, and no row is null
    or empty and no value null (every definition level the maximum)."""
    width = PLAIN_WIDTHS.get(chunk.physical_type)
    if (width is None or chunk.compression != "UNCOMPRESSED" or column.max_repetition_level != 1
            or chunk.dictionary_page_offset is not None
            or not set(chunk.encodings) <= {"PLAIN", "RLE"}):
        return None
    dtype = np.dtype(f"<{'i' if chunk.physical_type.startswith('INT') else 'f'}{width}")
    starts, values = [], []
    try:
        pages = _chunk_pages(data, chunk)
        for header, body, end in pages or ():
            if header[1] == DATA_PAGE and 5 in header:
                page = header[5]
                if page.get(2) != PLAIN or page.get(3) != RLE or page.get(4) != RLE:
                    return None
                count = page[1]
                rep_size = int.from_bytes(data[body:body + 4], "little")
                rep = _level_positions(data, body + 4, body + 4 + rep_size, count, 1, 0)
                body += 4 + rep_size
                def_size = int.from_bytes(data[body:body + 4], "little")
                defined = _all_levels(data, body + 4, body + 4 + def_size, count,
                                      column.max_definition_level.bit_length(),
                                      column.max_definition_level)
                body += 4 + def_size
            elif header[1] == DATA_PAGE_V2 and 8 in header:
                page = header[8]
                count, def_size, rep_size = page[1], page.get(5, 0), page.get(6, 0)
                if page.get(4) != PLAIN or page.get(2, 0):
                    return None
                rep = _level_positions(data, body, body + rep_size, count, 1, 0)
                defined = _all_levels(data, body + rep_size, body + rep_size + def_size,
                                      count, column.max_definition_level.bit_length(),
                                      column.max_definition_level)
                body += rep_size + def_size
            else:
                return None
            if rep is None or not defined or end - body != count * width:
                return None
            starts.append(rep + sum(len(v) for v in values))  # rows begin at level 0
            values.append(np.frombuffer(data, dtype, count, body))
    except (IndexError, ValueError, KeyError, AttributeError, TypeError):
        return None
    if pages is None or not values:
        return None
    bounds = np.append(np.concatenate(starts), sum(len(v) for v in values)).tolist()
    if len(bounds) != rows + 1 or bounds[0] != 0:
        return None
    if len(values) == 1:
        return [values[0][a:b] for a, b in zip(bounds[:-1], bounds[1:])]
    flat = np.cumsum([0] + [len(v) for v in values]).tolist()  # each page's first value
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        pieces = [v[max(a - lo, 0):b - lo] for v, lo, hi in zip(values, flat, flat[1:])
                  if lo < b and a < hi]
        out.append(pieces[0] if len(pieces) == 1 else np.concatenate(pieces))
    return out
