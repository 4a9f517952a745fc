"""``wrappers.cbf.checks``: the shared argument checks, known answers."""

import numpy as np
import pytest

from wrappers.cbf.checks import state_batch


def test_state_batch_is_a_contiguous_float64_copy_of_the_right_shape() -> None:
    x = np.arange(6, dtype=np.float32).reshape(3, 2).T  # (2, 3), not C-contiguous
    out = state_batch(x, 3)
    assert out.dtype == np.float64 and out.flags.c_contiguous and out.shape == (2, 3)
    np.testing.assert_array_equal(out, x)


@pytest.mark.parametrize("shape", [(3,), (2, 4), (1, 2, 3)])
def test_state_batch_names_the_wrong_shape(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match=rf"x must have shape \(B, 3\), got \({', '.join(map(str, shape))},?\)"):
        state_batch(np.zeros(shape), 3)
