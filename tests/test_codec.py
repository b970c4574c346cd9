import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from langtable import codec


@given(st.integers(-10, 10), st.integers(-10, 10))
def test_bins_text_round_trip(x, y):
    text = codec.format_bins(np.array([x, y]))
    assert text == f"{x} {y}"
    assert codec.parse(text).tolist() == [x, y]
    assert codec.to_bins(codec.decode(text)).tolist() == [x, y]


@given(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2))
def test_quantisation_error_is_at_most_half_a_bin_inside_range(dx, dy):
    d = np.array([dx, dy])
    q = codec.quantize(d)
    inside = np.abs(d) <= codec.ACTION_MAX
    assert np.all(np.abs(q - d)[inside] <= codec.BIN / 2 + 1e-12)
    assert np.all(np.abs(q) <= codec.ACTION_MAX + 1e-12)


def test_rounding_is_half_away_from_zero_and_symmetric():
    assert codec.to_bins(np.array([0.0025, -0.0025])).tolist() == [1, -1]
    assert codec.to_bins(np.array([0.0024, -0.0024])).tolist() == [0, 0]
    assert codec.to_bins(np.array([1.0, -1.0])).tolist() == [10, -10]


@pytest.mark.parametrize("bad", ["3", "a b", "11 0", "1  2 3", "1  2", " 1 2", "1 2 ", "+1 2", "01 2", "-0 1", "1.0 2", "", "3 4\n", "3\n 4", "3 4\t",
                                 "99999999999999999999999 0"])  # an OverflowError before
def test_malformed_strings_raise_quoting_the_string(bad):
    with pytest.raises(ValueError) as e:
        codec.parse(bad)
    assert repr(bad) in str(e.value)


def test_chunks():
    bins = np.array([[1, -2], [3, 4], [0, 0]])
    text = codec.format_bins(bins)
    assert text == "1 -2 3 4 0 0"
    assert codec.parse(text, k=3).tolist() == bins.tolist()
    with pytest.raises(ValueError, match=r"a chunk of 3 actions\? parse\(text, k=3\)"):
        codec.parse(text, k=2)
    with pytest.raises(ValueError, match=r"separated by single spaces$"):  # no hint: not a chunk
        codec.parse("1 2 3", k=2)
    for k in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="k .* integer >= 1"):
            codec.parse("1 2", k=k)


def test_nan_and_bad_bins_rejected():
    with pytest.raises(ValueError, match="NaN"):
        codec.to_bins(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="out of range"):
        codec.from_bins(np.array([11, 0]))
    with pytest.raises(ValueError, match="integers"):
        codec.from_bins(np.array([1.0, 0.0]))
