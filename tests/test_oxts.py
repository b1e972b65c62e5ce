import numpy as np
import pytest

from geoprep.errors import GeoprepError
from geoprep.kitti.discovery import find_drives
from geoprep.kitti.oxts import OXTS_FIELDS, read_oxts
from geoprep.kitti.timestamps import read_timestamps
from tests.conftest import DRIVE


def test_real_drive_parsed_exactly(real_drive):
    table = read_oxts(real_drive)
    assert len(OXTS_FIELDS) == 30 and len(table) == 154
    assert table.frames.tolist() == list(range(154))
    reference = np.stack([np.loadtxt(real_drive / "oxts" / "data" / f"{i:010d}.txt")
                          for i in (0, 77, 153)])
    np.testing.assert_array_equal(table.values[[0, 77, 153]], reference)
    assert table.column("roll")[0] == 0.022447
    np.testing.assert_array_equal(table.columns("navstat", "posmode")[0], [4, 4])
    np.testing.assert_array_equal(table.timestamps_ns,
                                  read_timestamps(real_drive / "oxts" / "timestamps.txt").ns)


def test_inventory_reports_frames_per_sensor(kitti_sample):
    (drive,) = find_drives(kitti_sample)
    assert drive.name == DRIVE and drive.number == "0005"
    assert drive.inventory() == {"oxts": 154, "image_02": 6, "image_03": 6, "velodyne_points": 6}
    assert find_drives(kitti_sample / "2011_09_26") == [drive]
    assert find_drives(drive.path) == [drive]


def _packet(sample_copy, frame):
    return sample_copy / "2011_09_26" / DRIVE / "oxts" / "data" / f"{frame:010d}.txt"


@pytest.mark.parametrize("mutate, message", [
    (lambda t: " ".join(t.split()[:29]), r"0000000007.txt:1: expected 30 fields, found 29"),
    (lambda t: t.replace(t.split()[4], "abc", 1), r"0000000007.txt:1: field 5 \(pitch\) is not a "
                                                  "number: 'abc'"),
    (lambda t: t.replace(t.split()[11], "nan", 1), r"0000000007.txt:1: field 12 \(ax\) is not "
                                                   "finite"),
])
def test_bad_packet_named_and_skippable(sample_copy, mutate, message):
    path = _packet(sample_copy, 7)
    path.write_text(mutate(path.read_text()))
    drive = sample_copy / "2011_09_26" / DRIVE
    with pytest.raises(GeoprepError, match=message):
        read_oxts(drive)
    table = read_oxts(drive, on_error="skip")
    assert len(table) == 153 and 7 not in table.frames
    assert [s.path.endswith("0000000007.txt") for s in table.skipped] == [True]


def test_blank_timestamp_line(sample_copy):
    drive = sample_copy / "2011_09_26" / DRIVE
    stamps = drive / "oxts" / "timestamps.txt"
    lines = stamps.read_text().split("\n")
    lines[3] = ""
    stamps.write_text("\n".join(lines))
    with pytest.raises(GeoprepError, match=r"timestamps.txt:4: blank timestamp for frame 3"):
        read_oxts(drive)
    table = read_oxts(drive, on_error="skip")
    assert 3 not in table.frames and len(table) == 153
    assert table.skipped[0].line == 4


def test_drive_without_oxts(sample_copy):
    import shutil

    drive = sample_copy / "2011_09_26" / DRIVE
    shutil.rmtree(drive / "oxts")
    with pytest.raises(GeoprepError, match="drive has no OXTS packets"):
        read_oxts(drive)


@pytest.mark.parametrize("layout", ["empty", "unrelated"])
def test_empty_or_unrecognised_root(tmp_path, layout):
    if layout == "unrelated":
        (tmp_path / "photos" / "x").mkdir(parents=True)
    with pytest.raises(GeoprepError, match="no KITTI raw drive found"):
        find_drives(tmp_path)


def test_miscounted_packets_that_sum_to_the_right_total_are_caught(sample_copy):
    """29 fields in one file and 31 in the next add up to 60: the per-packet check must
    still name the first bad file."""
    a, b = _packet(sample_copy, 20), _packet(sample_copy, 21)
    tokens_a, tokens_b = a.read_text().split(), b.read_text().split()
    a.write_text(" ".join(tokens_a[:29]))
    b.write_text(" ".join(tokens_b + ["4"]))
    with pytest.raises(GeoprepError, match=r"0000000020.txt:1: expected 30 fields, found 29"):
        read_oxts(sample_copy / "2011_09_26" / DRIVE)


def _stamps(drive):
    path = drive / "oxts" / "timestamps.txt"
    return path, path.read_text().rstrip("\n").split("\n")


def test_a_deleted_timestamp_line_is_placed_at_its_gap(sample_copy):
    """Line 78 of the real drive deleted: ``fail`` names the file, the line after the gap
    and the gap; ``skip`` leaves packet 77 out and every later packet keeps its true time."""
    drive = sample_copy / "2011_09_26" / DRIVE
    path, lines = _stamps(drive)
    truth = read_timestamps(path).ns
    del lines[77]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(GeoprepError, match=r"timestamps.txt:78: 1 timestamp line\(s\) missing "
                                           r"\(gap of 2\d\d ms after line 77\)$"):
        read_oxts(drive)
    table = read_oxts(drive, on_error="skip")
    assert table.frames.tolist() == [f for f in range(154) if f != 77]
    np.testing.assert_array_equal(table.timestamps_ns, np.delete(truth, 77))
    assert [(s.line, s.reason.split(":")[0]) for s in table.skipped] == [
        (78, "no timestamp line for frame 77")]
    assert list(table.lost) == [77]


def test_a_dropped_packet_gap_with_every_line_present_is_no_error(sample_copy):
    """Real drives drop OXTS packets: the times jump by two periods but the file has a
    line per packet. Nothing is refused and every time is the file's."""
    drive = sample_copy / "2011_09_26" / DRIVE
    path, lines = _stamps(drive)
    del lines[40]  # packet 40 never logged: later packets renumbered, one file fewer
    path.write_text("\n".join(lines) + "\n")
    (drive / "oxts" / "data" / "0000000153.txt").unlink()
    table = read_oxts(drive)
    assert len(table) == 153 and table.skipped == ()
    np.testing.assert_array_equal(table.timestamps_ns, read_timestamps(path).ns)


def test_missing_lines_the_gaps_do_not_account_for_are_refused_under_both_policies(sample_copy):
    """A dropped packet's gap (after line 40) and a line deleted at line 101: one line is
    missing and two gaps could hold it, so no packet after line 40 has a time to trust."""
    drive = sample_copy / "2011_09_26" / DRIVE
    path, lines = _stamps(drive)
    del lines[40]  # a real gap (packet dropped), files renumbered: 153 packets
    (drive / "oxts" / "data" / "0000000153.txt").unlink()
    del lines[100]  # and a line deleted: 152 lines for 153 packets, 2 gaps
    path.write_text("\n".join(lines) + "\n")
    for policy in ("fail", "skip"):
        with pytest.raises(GeoprepError, match=r"timestamps.txt:41: 1 timestamp line\(s\) "
                                               r"missing \(152 lines for 153 frames\), but the "
                                               r"gaps .* hold 2 .*no frame's time can be trusted"):
            read_oxts(drive, on_error=policy)


@pytest.mark.parametrize("index", [0, 153])
def test_a_line_lost_at_either_end_is_refused_under_both_policies(sample_copy, index):
    drive = sample_copy / "2011_09_26" / DRIVE
    path, lines = _stamps(drive)
    del lines[index]
    path.write_text("\n".join(lines) + "\n")
    for policy in ("fail", "skip"):
        with pytest.raises(GeoprepError, match=r"timestamps.txt: 1 timestamp line\(s\) missing "
                                               r"\(153 lines for 154 frames\) and no gap"):
            read_oxts(drive, on_error=policy)
