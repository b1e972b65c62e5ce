"""The validation fraction (``build-shards --val-fraction``): whole blocks of a drive go to
one split, the draw is deterministic, and a small build keeps a train split (and a val
split wherever it has two blocks)."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from geoprep.kitti.splits import Sample
from geoprep.shards.plan import VAL_BLOCK, _unit_hash, fraction_splits

DATE = "2011_09_26"
DRIVES = [f"{DATE}_drive_{n:04d}_sync" for n in (1, 2, 5)]

samples_st = st.lists(st.builds(Sample, date=st.just(DATE), drive=st.sampled_from(DRIVES),
                                frame=st.integers(0, 5 * VAL_BLOCK), side=st.sampled_from("lr")),
                      min_size=1, max_size=60, unique=True)


def block(s: Sample) -> tuple[str, int]:
    return s.drive, s.frame // VAL_BLOCK


@settings(max_examples=200, deadline=None)
@given(samples=samples_st, fraction=st.floats(0.0, 0.99))
def test_blocks_stay_whole_and_a_train_split_is_always_kept(samples, fraction):
    splits = fraction_splits(samples, fraction)
    assert sorted(s for ss in splits.values() for s in ss) == sorted(samples)
    blocks = {name: {block(s) for s in ss} for name, ss in splits.items()}
    assert not blocks.get("train", set()) & blocks.get("val", set())  # no block straddles
    assert splits["train"]  # whatever the draw, there is something to train on
    if fraction > 0 and len({block(s) for s in samples}) > 1:
        assert splits["val"]  # and with two blocks or more, something to validate on
    assert fraction_splits(list(reversed(samples)), fraction) == splits  # order-free


def test_a_drive_of_one_block_trains_at_any_fraction():
    """The real KITTI sample's case: six frames, one block, which the hash draws to val at
    the default fraction; train keeps it."""
    samples = [Sample(DATE, DRIVES[0], f, side) for f in range(6) for side in "lr"]
    for fraction in (0.0, 0.1, 0.5, 0.99):
        assert fraction_splits(samples, fraction) == {"train": samples}


def test_every_block_drawn_gives_train_back_the_highest():
    samples = [Sample(DATE, d, f, "l") for d in DRIVES for f in range(0, 3 * VAL_BLOCK, 3)]
    fraction = max(_unit_hash(f"{s.drive}/{s.frame // VAL_BLOCK}") for s in samples) + 1e-9
    splits = fraction_splits(samples, fraction)  # a fraction that draws every block
    assert len({block(s) for s in splits["train"]}) == 1
    assert len({block(s) for s in splits["val"]}) == 3 * len(DRIVES) - 1


def test_test_drives_are_left_out_of_both():
    samples = [Sample(DATE, d, f, "l") for d in DRIVES for f in range(0, 40, 4)]
    splits = fraction_splits(samples, 0.3, exclude_drives=frozenset({DRIVES[1]}))
    assert {s.drive for ss in splits.values() for s in ss} == {DRIVES[0], DRIVES[2]}
