"""Bad command-line arguments and hostile file names: one line naming the argument before any
work, paths shown as they are (no rich markup or emoji), and no libpng noise (issue 13 item 11)."""

import os
import struct
import subprocess
import sys
import zlib

import cv2
import numpy as np
import pytest

from panocal.calibration.boards import parse_board
from panocal.errors import ParameterError
from panocal.io import save_calibration
from panocal.synth.camera import default_camera

from panocal.testing import assert_one_line
from panocal.testing import run_panocal as panocal


def _png(path, crc_error=False):
    """A small grey PNG; with ``crc_error`` a tEXt chunk with a wrong CRC, which libpng warns about
    on its own (``libpng warning: tEXt: CRC error``) from C, on file descriptor 2."""
    ok, buf = cv2.imencode(".png", np.full((64, 64), 128, np.uint8))
    data = bytes(buf)
    if crc_error:
        body = b"tEXt" + b"Comment\x00hello"
        chunk = struct.pack(">I", len(body) - 4) + body + struct.pack(">I", zlib.crc32(body) ^ 1)
        data = data[:33] + chunk + data[33:]
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------------------------------------
# --board
# ---------------------------------------------------------------------------------------------
BAD_BOARDS = [
    "checkerboard:9x6:1e300", "checkerboard:9x6:nan", "checkerboard:9x6:inf", "checkerboard:9x6:0",
    "checkerboard:9x6:-0.04", "checkerboard:9x6:1e-300", "checkerboard:100000x100000:0.04",
    "checkerboard:9x6", "checkerboard:" + "9" * 5000 + "x6:0.04", "charuco:6x8:1e300:0.03",
    "charuco:6x8:0.04:nan", "charuco:6x8:0.04:inf", "charuco:6x8:0.04:0.05", "charuco:5000x5000:0.04:0.03",
    "charuco:6x8:0.04:0.03:NOT_A_DICT", "hexagons:9x6:0.04",
]


@pytest.mark.parametrize("spec", BAD_BOARDS)
def test_parse_board_refuses_bad_and_absurd_boards_naming_the_argument(spec):
    with pytest.raises(ParameterError) as err:
        parse_board(spec)
    msg = str(err.value)
    assert msg.startswith("--board ") and "\n" not in msg and len(msg) < 400, msg


def test_parse_board_keeps_real_boards():
    assert parse_board("checkerboard:9x6:0.04").square == 0.04
    assert parse_board("checkerboard:30x20:1.0").cols == 30
    assert parse_board("charuco:6x8:0.04:0.03:DICT_5X5_100").marker == 0.03


@pytest.mark.parametrize("spec", ["checkerboard:9x6:1e300", "checkerboard:9x6:nan", "charuco:6x8:1e300:0.03",
                                  "checkerboard:100000x100000:0.04"])
def test_calibrate_cli_refuses_a_bad_board_in_one_line(tmp_path, spec):
    img = _png(tmp_path / "view.png")
    line = assert_one_line(panocal(tmp_path, "calibrate", "--board", spec, img, "-o", tmp_path / "c.json"),
                           "--board")
    assert spec in line
    assert not (tmp_path / "c.json").exists()


# ---------------------------------------------------------------------------------------------
# -o: calibrate writes a file, reprocess a folder
# ---------------------------------------------------------------------------------------------
def _unwritable(tmp_path):
    """A place no one can write: under a regular file (even root cannot)."""
    f = tmp_path / "plain.txt"
    f.write_text("x")
    return f / "sub"


def test_calibrate_refuses_an_output_folder_before_any_work(tmp_path):
    out = tmp_path / "outdir"
    out.mkdir()
    img = _png(tmp_path / "view.png")
    assert_one_line(panocal(tmp_path, "calibrate", "--board", "checkerboard:9x6:0.04", img, "-o", out),
                    "-o", str(out), "folder")


def test_calibrate_refuses_an_unwritable_output_before_any_work(tmp_path):
    out = _unwritable(tmp_path) / "c.json"
    img = _png(tmp_path / "view.png")
    assert_one_line(panocal(tmp_path, "calibrate", "--board", "checkerboard:9x6:0.04", img, "-o", out),
                    "-o", str(out))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_calibrate_refuses_a_read_only_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        img = _png(tmp_path / "view.png")
        assert_one_line(panocal(tmp_path, "calibrate", "--board", "checkerboard:9x6:0.04", img, "-o",
                                ro / "c.json"), "-o", "not writable")
    finally:
        ro.chmod(0o700)


def test_calibrate_refuses_a_report_folder_that_is_a_file(tmp_path):
    rep = tmp_path / "report.html"
    rep.write_text("x")
    img = _png(tmp_path / "view.png")
    assert_one_line(panocal(tmp_path, "calibrate", "--board", "checkerboard:9x6:0.04", img, "-o",
                            tmp_path / "c.json", "--report", rep), "--report", str(rep))
    assert rep.read_text() == "x"


def test_reprocess_refuses_an_output_that_is_a_file(tmp_path):
    out = tmp_path / "out.txt"
    out.write_text("keep me")
    line = assert_one_line(panocal(tmp_path, "reprocess", tmp_path / "no-session", "-o", out), "-o", str(out))
    assert "folder" in line and out.read_text() == "keep me"


def test_reprocess_refuses_an_unwritable_output(tmp_path):
    out = _unwritable(tmp_path)
    assert_one_line(panocal(tmp_path, "reprocess", tmp_path / "no-session", "-o", out), "-o", str(out))


def test_output_checks_accept_new_files_and_folders(tmp_path):
    from panocal.io.outputs import check_output_dir, check_output_file

    assert check_output_file(tmp_path / "new.json", "-o") == tmp_path / "new.json"
    (tmp_path / "old.json").write_text("{}")
    assert check_output_file(tmp_path / "old.json", "-o") == tmp_path / "old.json"  # rewritten atomically
    assert check_output_dir(tmp_path / "a" / "b", "-o") == tmp_path / "a" / "b"
    assert not (tmp_path / "a").exists()  # checking creates nothing
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.json"]


# ---------------------------------------------------------------------------------------------
# names shown as they are
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["flip1:a:", "[bold red]x[/]", "cam:smile:"])
def test_paths_with_rich_markup_or_emoji_codes_are_printed_verbatim(tmp_path, name):
    calib = save_calibration(tmp_path / f"{name}.json", default_camera())
    res = panocal(tmp_path, "info", calib)
    assert res.returncode == 0, res.stderr
    assert f"{name}.json: hyperbolic" in res.stdout, res.stdout
    # an unreadable image of that name: the warning names it verbatim
    bad = tmp_path / f"{name}.png"
    bad.write_bytes(b"not an image")
    res = panocal(tmp_path, "calibrate", "--board", "checkerboard:9x6:0.04", bad, "-o", tmp_path / "c.json")
    assert res.returncode == 1 and "internal error" not in res.stderr
    assert str(bad) in res.stderr, res.stderr


def test_terminal_console_keeps_emoji_codes_and_markup():
    from io import StringIO

    from panocal.terminal import Console, shown

    buf = StringIO()
    Console(file=buf, width=200).print(f"wrote {shown('flip1:a:/[b]x[/b].json')}")
    assert buf.getvalue().strip() == "wrote flip1:a:/[b]x[/b].json"


# ---------------------------------------------------------------------------------------------
# libpng's own warnings
# ---------------------------------------------------------------------------------------------
def test_libpng_warnings_do_not_reach_the_terminal(tmp_path):
    img = _png(tmp_path / "crc.png", crc_error=True)
    # libpng really does complain about this file, from C on fd 2
    probe = subprocess.run([sys.executable, "-c", f"import cv2; cv2.imread({str(img)!r})"], capture_output=True,
                           text=True)
    assert "libpng warning" in probe.stderr
    calib = save_calibration(tmp_path / "c.json", default_camera(64, 64))
    res = panocal(tmp_path, "unwarp", "--calib", calib, img, "-o", tmp_path / "out", "--width", 64)
    assert res.returncode == 0, res.stderr
    assert "libpng warning" not in res.stderr, res.stderr
    # a PNG that also fails to decode: panocal's own line names it, libpng's does not show
    broken = tmp_path / "broken.png"
    broken.write_bytes(img.read_bytes()[:60])
    res = panocal(tmp_path, "calibrate", "--board", "checkerboard:9x6:0.04", broken, img, "-o", tmp_path / "c2.json")
    assert "libpng warning" not in res.stderr and "internal error" not in res.stderr, res.stderr
    assert str(broken) in res.stderr, res.stderr
    # panocal's own messages still reach stderr
    assert res.stderr.strip().splitlines()[-1].startswith("panocal: ")
