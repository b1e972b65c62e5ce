import calendar

import numpy as np
import pytest

from geoprep.errors import GeoprepError
from geoprep.kitti.timestamps import MISSING, format_timestamp, read_timestamps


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
