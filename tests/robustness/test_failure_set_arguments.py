"""Bad arguments to the synthetic failure sets: one ParameterError line naming the set and the argument."""

from __future__ import annotations

import pytest

from panocal.errors import PanocalError
from panocal.synth.failure_sets import make_set


@pytest.mark.parametrize("kwargs, words", [
    ({"name": "paraboloid"}, ["unknown failure set 'paraboloid'", "paraboloid-telecentric"]),
    ({"name": ["ideal"]}, ["unknown failure set"]),
    ({"name": "ideal", "n_views": 0}, ["ideal", "n_views"]),
    ({"name": "tilt", "n_views": 2.5}, ["tilt", "n_views"]),
    ({"name": "tilt", "n_views": True}, ["tilt", "n_views"]),
    ({"name": "rim-cut", "width": 10}, ["rim-cut", "width"]),
    ({"name": "wide-angle", "height": 10**6}, ["wide-angle", "height"]),
    ({"name": "ideal", "seed": -1}, ["ideal", "seed"]),
])
def test_bad_arguments_are_one_line(kwargs, words):
    name = kwargs.pop("name")
    with pytest.raises(PanocalError) as exc:
        make_set(name, **kwargs)
    msg = str(exc.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg


def test_writing_images_of_a_set_without_images_is_refused(tmp_path):
    s = make_set("ideal", n_views=1, width=320, height=320)
    with pytest.raises(PanocalError, match="render=False"):
        s.write_images(tmp_path)
    assert not any(tmp_path.iterdir())
