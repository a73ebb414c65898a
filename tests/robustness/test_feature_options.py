"""Bad feature settings (issue 17, item 4): one clear ParameterError naming the setting, before any work."""

import numpy as np
import pytest

from panocal.errors import ParameterError
from panocal.reconstruct.matching import MatchOptions
from panocal.reconstruct.pipeline import reconstruct_set


@pytest.mark.parametrize("value", [0.0, -0.5, 1.5, float("nan"), float("inf"), "half"])
def test_a_detection_scale_outside_0_1_is_refused(value):
    with pytest.raises(ParameterError, match=r"^match options: detect_scale must be a number in \(0, 1\]"):
        MatchOptions(detect_scale=value)


@pytest.mark.parametrize("value", [0, -2, 1.5, "2", 10_000, True, np.int64(0)])
def test_a_bad_thread_count_is_refused_before_any_work(value):
    images = {"a": np.zeros((8, 8), np.uint8), "b": np.zeros((8, 8), np.uint8)}
    with pytest.raises(ParameterError, match=r"^reconstruct: threads must be an integer from 1 to 256"):
        reconstruct_set(images, {"a": None, "b": None}, {"a": np.eye(4), "b": np.eye(4)}, threads=value)


def test_a_numpy_integer_thread_count_is_taken():
    images = {"a": np.zeros((8, 8), np.uint8)}  # one camera: refused after the thread count is read
    with pytest.raises(ParameterError, match="need images from two or more cameras"):
        reconstruct_set(images, {"a": None}, {"a": np.eye(4)}, threads=np.int64(2))
