import calendar
from pathlib import Path

import numpy as np
import pytest

from geoprep.errors import GeoprepError
from geoprep.kitti.timestamps import (MISSING, Timestamps, align_lines, format_timestamp,
                                      read_timestamps)


def _expected_ns(text: str) -> int:
    day, clock = text.split(" ")
    whole, frac = clock.split(".")
    seconds = calendar.timegm(tuple(int(v) for v in day.split("-") + whole.split(":")) + (0, 0, 0))
    return seconds * 10**9 + int(frac.ljust(9, "0"))


def test_real_timestamps_exact_to_the_nanosecond(real_drive):
    path = real_drive / "oxts" / "timestamps.txt"
    lines = path.read_text().splitlines()
    stamps = read_timestamps(path)
    assert len(stamps) == 154
    assert stamps.ns.dtype == np.int64
    assert stamps.ns.tolist() == [_expected_ns(line) for line in lines]
    assert stamps.ns[0] == 1317042272349659964
    assert format_timestamp(stamps.ns[5]) == lines[5]


def test_no_final_newline_blank_lines_and_short_fractions(tmp_path):
    path = tmp_path / "timestamps.txt"
    path.write_text("2011-09-26 13:04:32.349659964\n\n2011-09-26 13:04:32.5\n"
                    "2011-09-26 23:59:59.999999999")
    stamps = read_timestamps(path)
    assert stamps.ns.tolist() == [_expected_ns("2011-09-26 13:04:32.349659964"), MISSING,
                                  _expected_ns("2011-09-26 13:04:32.500000000"),
                                  _expected_ns("2011-09-26 23:59:59.999999999")]
    assert stamps.blank_frames().tolist() == [1]
    with pytest.raises(GeoprepError, match=r"timestamps.txt:2: blank timestamp for frame 1"):
        stamps.at(1)


def test_pykitti_loses_digits_geoprep_does_not(kitti_sample, real_drive):
    """pykitti parses with %f (microseconds); geoprep keeps all nine digits."""
    import pykitti

    theirs = pykitti.raw(str(kitti_sample), "2011_09_26", "0005").timestamps
    ours = read_timestamps(real_drive / "oxts" / "timestamps.txt").ns
    assert len(theirs) == ours.size
    micro = np.array([(t.hour * 3600 + t.minute * 60 + t.second) * 10**6 + t.microsecond
                      for t in theirs], dtype=np.int64)
    ours_micro = (ours % (86400 * 10**9)) // 1000
    np.testing.assert_array_equal(micro, ours_micro)
    assert np.count_nonzero(ours % 1000) > 100


def test_malformed_line_named(tmp_path):
    path = tmp_path / "timestamps.txt"
    path.write_text("2011-09-26 13:04:32.349659964\n2011/09/26 13:04:32\n")
    with pytest.raises(GeoprepError, match=r"timestamps.txt:2: not a timestamp"):
        read_timestamps(path)


def _stamps(ns) -> Timestamps:
    return Timestamps(Path("t.txt"), np.asarray(ns, dtype=np.int64))


_P = 100_000_000
_TIMES = 10 ** 18 + np.arange(10) * _P + np.array([0, 3, -2, 5, 1, -4, 2, 0, 3, 1]) * 10 ** 6


def test_align_lines_places_missing_lines_at_the_gaps():
    kept = [0, 1, 3, 4, 5, 8, 9]  # lines 2, 6 and 7 deleted: two gaps, holding 1 and 2
    aligned = align_lines(_stamps(_TIMES[kept]), 10)
    assert aligned.located and aligned.missing.tolist() == [2, 6, 7]
    np.testing.assert_array_equal(aligned.ns[kept], _TIMES[kept])
    assert (aligned.ns[[2, 6, 7]] == MISSING).all()
    assert aligned.line_of.tolist() == [1, 2, 0, 3, 4, 5, 0, 0, 6, 7]
    assert str(aligned.error).startswith("t.txt:3: 3 timestamp line(s) missing (gap of 2")
    assert str(aligned.error).endswith("ms after line 2, and 1 more gap(s))")


def test_align_lines_keeps_a_blank_line_and_a_full_file_as_they_are():
    blank = _TIMES.copy()
    blank[4] = MISSING
    full = align_lines(_stamps(blank), 10)
    assert full.error is None and (full.ns == blank).all()
    short = align_lines(_stamps(np.delete(blank, 7)), 10)  # a blank line and a deleted one
    assert short.missing.tolist() == [7] and short.ns[4] == MISSING
    assert short.line_of[[4, 6, 7, 8]].tolist() == [5, 7, 0, 8]


def test_align_lines_refuses_what_it_cannot_place():
    dropped = np.delete(_TIMES, 5)  # a real dropped packet: a gap, 9 lines for 9 packets
    assert align_lines(_stamps(dropped), 9).error is None
    with pytest.raises(GeoprepError, match=r"t.txt:3: 1 timestamp line\(s\) missing \(8 lines "
                                           r"for 9 frames\), but the gaps .* hold 2"):
        align_lines(_stamps(np.delete(dropped, 2)), 9)
    tail = align_lines(_stamps(_TIMES[1:]), 10)  # no gap: start or end cannot be told
    assert not tail.located and "no gap in the times" in str(tail.error)
