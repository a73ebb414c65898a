"""Bad point-cloud files read by panocal.reconstruct.export.read_ply (plyfile underneath): one
PanocalError naming the file, never plyfile's or numpy's own exception."""

import numpy as np
import pytest

from panocal.errors import PanocalError
from panocal.reconstruct.export import read_ply, write_ply

HEAD = (b"ply\nformat binary_little_endian 1.0\nelement vertex %d\nproperty double x\nproperty double y\n"
        b"property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
        b"property float sigma\nproperty uchar views\nend_header\n")


@pytest.fixture
def good(tmp_path):
    return write_ply(tmp_path / "good.ply", np.zeros((3, 3)), np.zeros((3, 3)), np.ones(3), [2] * 3)


@pytest.mark.parametrize("name, data, match", [
    ("empty.ply", b"", "not a PLY file"),
    ("text.ply", b"hello\n", "not a PLY file"),
    ("nohead.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n", "not a PLY file"),
    ("huge.ply", HEAD % 10**15, "truncated"),
    ("negative.ply", HEAD.replace(b"vertex %d", b"vertex -4"), "not a PLY file"),
    ("nonascii.ply", b"ply\nformat binary_little_endian 1.0\ncomment \xff\xfe\n" + (HEAD % 0)[35:], None),
    ("faces.ply", b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
                  b"end_header\n\x03" + b"\0" * 12, "not a panocal point cloud"),
    ("props.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty double x\nend_header\n"
                  + b"\0" * 8, "not a panocal point cloud"),
    ("list.ply", HEAD.replace(b"property uchar views", b"property list uchar int views") % 0,
     "not a panocal point cloud"),
])
def test_bad_ply_is_one_panocal_error_naming_the_file(tmp_path, name, data, match):
    p = tmp_path / name
    p.write_bytes(data)
    if match is None:  # a header comment that is not ASCII: read or refused, but never a crash
        try:
            assert len(read_ply(p)) == 0
        except PanocalError as exc:
            assert name in str(exc) and "\n" not in str(exc)
        return
    with pytest.raises(PanocalError, match=match) as e:
        read_ply(p)
    assert name in str(e.value) and "\n" not in str(e.value)


def test_truncated_and_padded_ply(tmp_path, good):
    data = good.read_bytes()
    for name, cut in (("cut.ply", data[:-1]), ("half.ply", data[: len(data) - 20])):
        (tmp_path / name).write_bytes(cut)
        with pytest.raises(PanocalError, match=f"{name}: truncated"):
            read_ply(tmp_path / name)
    (tmp_path / "dir.ply").mkdir()
    with pytest.raises(PanocalError, match="dir.ply: cannot read"):
        read_ply(tmp_path / "dir.ply")
