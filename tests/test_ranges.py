"""Face-range selections: syntax, every error, and the parse/format round trip."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lvstudio.engine.errors import InputError
from lvstudio.engine.ranges import format_ranges, parse_ranges


def test_single_range_is_inclusive():
    assert parse_ranges("619-1717", 45626).tolist() == list(range(619, 1718))


def test_pieces_whitespace_and_single_indices():
    got = parse_ranges(" 11616 - 11618 ,0-2, 5 ", 20000)
    assert got.tolist() == [0, 1, 2, 5, 11616, 11617, 11618]
    assert got.dtype == np.int64


def test_last_face_is_valid_and_one_based_shifts():
    assert parse_ranges("9", 10).tolist() == [9]
    assert parse_ranges("1-3,10", 10, one_based=True).tolist() == [0, 1, 2, 9]


@pytest.mark.parametrize(
    ("text", "n", "one_based", "pattern"),
    [
        ("1717-619", 45626, False, r"'1717-619' is reversed: write it as '619-1717'"),
        ("", 10, False, "empty"),
        ("   ", 10, False, "empty"),
        ("1-3,,5", 10, False, "empty piece"),
        ("1-3,", 10, False, "empty piece"),
        ("1.5", 10, False, r"'1.5' is not an index"),
        ("a-7", 10, False, r"'a-7' is not an index"),
        ("3-", 10, False, r"'3-' is not an index"),
        ("-4", 10, False, r"'-4': negative index -4"),
        ("2--4", 10, False, "negative index -4"),
        (
            "10",
            10,
            False,
            r"index 10 is out of range; the file has 10 faces \(valid indices are 0..9\)",
        ),
        ("5-12", 10, False, r"'5-12': index 12 is out of range; the file has 10 faces"),
        (
            "0",
            10,
            True,
            r"index 0 is out of range; the file has 10 faces \(valid indices are 1..10\)",
        ),
        ("11", 10, True, r"valid indices are 1..10"),
    ],
)
def test_errors_name_the_piece_and_the_face_count(text, n, one_based, pattern):
    with pytest.raises(InputError, match=pattern):
        parse_ranges(text, n, one_based=one_based)


@pytest.mark.parametrize(
    ("text", "first", "second"),
    [
        ("0-10,5-20", "0-10", "5-20"),
        ("5-20,0-10", "5-20", "0-10"),
        ("0-3,7,7", "7", "7"),
        ("0-3,2", "0-3", "2"),
        ("30-40, 0-100, 200", "30-40", "0-100"),
        ("0-2,3-5,5-9", "3-5", "5-9"),
    ],
)
def test_overlapping_pieces_are_both_named(text, first, second):
    with pytest.raises(InputError, match="overlap") as err:
        parse_ranges(text, 1000)
    assert f"'{first}'" in str(err.value)
    assert f"'{second}'" in str(err.value)


def test_adjacent_ranges_do_not_overlap():
    assert parse_ranges("0-2,3-5", 10).tolist() == list(range(6))


def test_format_is_compact():
    assert format_ranges([0, 1, 2, 3, 7, 9, 10]) == "0-3,7,9-10"
    assert format_ranges(np.arange(619, 1718)) == "619-1717"
    assert format_ranges([5, 3, 4, 4]) == "3-5"
    assert format_ranges([]) == ""
    assert format_ranges([0, 9], one_based=True) == "1,10"


@given(st.sets(st.integers(0, 499), min_size=1), st.booleans())
def test_round_trip(indices, one_based):
    idx = np.array(sorted(indices))
    text = format_ranges(idx, one_based=one_based)
    np.testing.assert_array_equal(parse_ranges(text, 500, one_based=one_based), idx)
    # The text is minimal: no two pieces could be merged.
    assert text.count(",") == int(np.count_nonzero(np.diff(idx) != 1))
