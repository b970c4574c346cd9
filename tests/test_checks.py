import math

import numpy as np
import pytest

from langtable.checks import nonneg


@pytest.mark.parametrize("bad", [-1, -0.5, math.nan, math.inf, -math.inf, True, "1", None])
def test_nonneg_names_the_flag_and_the_value(bad):
    with pytest.raises(ValueError, match=r"--escape must be finite and >= 0, got "):
        nonneg("--escape", bad)


def test_nonneg_returns_a_float_and_takes_numpy_scalars():
    assert nonneg("stick", 0) == 0.0 and isinstance(nonneg("stick", 0), float)
    assert nonneg("stick", np.float32(0.5)) == 0.5
    with pytest.raises(ValueError, match="noise must be a finite std in metres >= 0, got -0.1"):
        nonneg("noise", -0.1, "a finite std in metres >= 0")
