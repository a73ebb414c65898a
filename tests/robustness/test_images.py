"""Image files as an attacker or an unlucky crew makes them: huge declared sizes, name collisions,
images OpenCV refuses, absurd numeric flags (issue 13, items 4, 7 (images) and 11 (unwarp flags)).

A crafted PNG of 0.4 MB declares 20000 x 20000 px: every command that reads images must refuse it
from its header, in one line naming the file, its size and ``--max-pixels``, without decoding it.
"""

import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from panocal.io import Calibration, save_calibration
from panocal.synth.camera import default_camera

PANOCAL = str(Path(sys.executable).parent / "panocal")
SIZE = 320


# ---------------------------------------------------------------------------------------------
# crafted files
# ---------------------------------------------------------------------------------------------
def _zeros_zlib(n: int, chunk: int = 1 << 20) -> bytes:
    """A zlib stream of ``n`` zero bytes (n >= chunk), built from repeated full-flush blocks: the
    0.4 MB IDAT of a 20000 x 20000 black PNG in milliseconds."""
    c = zlib.compressobj(9)
    z = bytes(chunk)
    first = c.compress(z) + c.flush(zlib.Z_FULL_FLUSH)
    block = c.compress(z) + c.flush(zlib.Z_FULL_FLUSH)
    k, rem = divmod(n, chunk)
    tail = c.compress(bytes(rem)) + c.flush(zlib.Z_FINISH)
    return first + block * (k - 1) + tail[:-4] + struct.pack(">I", ((n % 65521) << 16) | 1)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def crafted_png(w: int, h: int, *, full: bool = True) -> bytes:
    """A valid 8-bit grey PNG of w x h black pixels (``full``), or only its header and a stub IDAT."""
    idat = _zeros_zlib(h * (w + 1)) if full else zlib.compress(bytes(w + 1))
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + _chunk(b"IDAT", idat) + _chunk(b"IEND", b""))


@pytest.fixture(scope="module")
def huge_png(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("huge") / "huge.png"
    p.write_bytes(crafted_png(20000, 20000))
    assert p.stat().st_size < 500_000  # a small file...
    return p


def run(args, cwd, **kw):
    return subprocess.run([PANOCAL, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300, **kw)


def assert_clean(res):
    """No traceback, no internal error, the last stderr line is panocal's one-line error (if any)."""
    err = res.stderr
    assert "Traceback" not in err and "internal error" not in err, err
    return [ln for ln in err.splitlines() if ln.strip()]


def _measured(args, cwd, rss_file: Path, limit_gb: float = 6.0):
    """Run panocal under a wrapper that caps its address space (so a regression cannot take the
    machine's memory) and writes its peak resident set size (kB) to ``rss_file``."""
    wrapper = ("import resource, subprocess, sys\n"
               f"lim = int({limit_gb} * 2**30)\n"
               "pre = lambda: resource.setrlimit(resource.RLIMIT_AS, (lim, lim))\n"
               "p = subprocess.run(sys.argv[2:], preexec_fn=pre)\n"
               "open(sys.argv[1], 'w').write(str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss))\n"
               "sys.exit(p.returncode)\n")
    res = subprocess.run([sys.executable, "-c", wrapper, str(rss_file), PANOCAL, *map(str, args)],
                         capture_output=True, text=True, cwd=cwd, timeout=300)
    return res, int(rss_file.read_text()) * 1024


@pytest.fixture(scope="module")
def calib(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("calib")
    return save_calibration(d / "cam.json", Calibration(model=default_camera(SIZE, SIZE), image_size=(SIZE, SIZE)))


def _image(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 255, (SIZE, SIZE), dtype=np.uint8), (0, 0), 3)


# ---------------------------------------------------------------------------------------------
# the header reader
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix,channels,dtype", [
    (".png", 1, np.uint8), (".png", 3, np.uint16), (".png", 4, np.uint8), (".jpg", 1, np.uint8), (".jpg", 3, np.uint8),
    (".tif", 1, np.uint16), (".tif", 3, np.float32), (".bmp", 3, np.uint8), (".pgm", 1, np.uint16),
    (".ppm", 3, np.uint8), (".webp", 3, np.uint8), (".webp", 4, np.uint8),
], ids=str)
def test_header_size_matches_the_decoded_image_for_every_format(tmp_path, suffix, channels, dtype):
    from panocal.io.images import image_size_from_header, read_image

    img = np.zeros((37, 53) if channels == 1 else (37, 53, channels), dtype)
    p = tmp_path / f"x{suffix}"
    try:
        ok = cv2.imwrite(str(p), img)
    except cv2.error:
        ok = False
    if not ok:
        pytest.skip(f"OpenCV cannot write {dtype.__name__} x{channels} as {suffix}")
    w, h, _ = image_size_from_header(p)
    assert (w, h) == (53, 37)
    decoded = read_image(p)
    assert decoded.shape[:2] == (37, 53)


def test_bigtiff_and_progressive_jpeg_headers(tmp_path):
    from panocal.io.images import image_size_from_header

    # BigTIFF: header, then IFD 0 with ImageWidth (LONG8) and ImageLength (SHORT)
    ifd = struct.pack("<Q", 2) + struct.pack("<HHQQ", 256, 16, 1, 70000) + struct.pack("<HHQ8s", 257, 3, 1,
                                                                                         struct.pack("<H", 9))
    (tmp_path / "big.tif").write_bytes(b"II+\x00" + struct.pack("<HHQ", 8, 0, 16) + ifd + bytes(8))
    assert image_size_from_header(tmp_path / "big.tif")[:2] == (70000, 9)
    # OpenEXR: magic, version, attributes (name, type, size, value) up to an empty name
    attr = b"channels\0chlist\0" + struct.pack("<i", 3) + b"\0\0\0"
    attr += b"dataWindow\0box2i\0" + struct.pack("<iiiii", 16, 10, 20, 109, 69)
    (tmp_path / "x.exr").write_bytes(b"v/1\x01" + struct.pack("<I", 2) + attr + b"\0")
    assert image_size_from_header(tmp_path / "x.exr") == (100, 50, "OpenEXR")
    ok, buf = cv2.imencode(".jpg", _image(), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    (tmp_path / "p.jpg").write_bytes(buf.tobytes())
    assert image_size_from_header(tmp_path / "p.jpg")[:2] == (SIZE, SIZE)


@pytest.mark.parametrize("content,expected", [
    (b"", "cannot read image (not a PNG, JPEG, TIFF, BMP, PNM, WebP or OpenEXR file)"),
    (b"hello world, not an image", "cannot read image (not a PNG"),
    (b"\x89PNG\r\n\x1a\n\x00\x00", "cannot read image (bad PNG header: the header is truncated)"),
    (b"\xff\xd8\xff\xe0\x00\x10JFIF", "cannot read image (bad JPEG header"),
    (b"\xff\xd8\xff\xda\x00\x08" + bytes(8), "no frame header"),
    (b"II*\x00\xff\xff\xff\x7f", "cannot read image (bad TIFF header"),
    (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", 0, 5, 8, 0, 0, 0, 0)), "declares 0x5 px"),
])
def test_bad_headers_are_one_line_naming_the_file(tmp_path, content, expected):
    from panocal.io.images import ImageError, read_image

    p = tmp_path / "bad.img"
    p.write_bytes(content)
    with pytest.raises(ImageError) as e:
        read_image(p)
    msg = str(e.value)
    assert msg.startswith(str(p)) and expected in msg and "\n" not in msg


def test_a_20000x20000_header_is_refused_without_decoding(huge_png):
    from panocal.io.images import ImageTooLargeError, check_image_size, parse_max_pixels, read_image

    with pytest.raises(ImageTooLargeError, match=r"huge.png: the PNG declares 20000x20000 px \(400.0 megapixels\), "
                                                 r"over the limit of 100 megapixels; pass --max-pixels 400000000"):
        read_image(huge_png)
    assert check_image_size(huge_png, max_pixels=parse_max_pixels("400M")) == (20000, 20000)
    with pytest.raises(ImageTooLargeError):
        check_image_size(huge_png, max_pixels=parse_max_pixels("399999999"))


@pytest.mark.parametrize("text", ["nan", "inf", "-5", "0", "1e400", "lots", "12Q", "1e13"])
def test_bad_max_pixels_values_name_the_flag(text):
    from panocal.io.images import ImageError, parse_max_pixels

    with pytest.raises(ImageError, match="--max-pixels: expected a pixel count"):
        parse_max_pixels(text)


# ---------------------------------------------------------------------------------------------
# through the commands
# ---------------------------------------------------------------------------------------------
def test_calibrate_refuses_a_huge_png_from_its_header_in_small_memory(huge_png, tmp_path):
    res, rss = _measured(["calibrate", "--board", "checkerboard:9x6:0.06", huge_png, "-o", tmp_path / "c.json"],
                         tmp_path, tmp_path / "rss")
    lines = assert_clean(res)
    assert res.returncode == 1
    named = [ln for ln in lines if "huge.png" in ln]
    assert len(named) == 1 and "20000x20000 px" in named[0] and "--max-pixels" in named[0], lines
    assert lines[-1].startswith("panocal: ")
    assert rss < 1 << 30, f"peak RSS {rss / 2**20:.0f} MB"
    assert not (tmp_path / "c.json").exists()


def test_every_command_that_reads_images_has_max_pixels(capsys):
    from panocal.cli import build_parser

    parser = build_parser()
    for cmd in (["calibrate"], ["unwarp"], ["reconstruct"], ["rig", "calibrate"]):
        with pytest.raises(SystemExit) as e:
            parser.parse_args([*cmd, "--help"])
        assert e.value.code == 0 and "--max-pixels" in capsys.readouterr().out, cmd


def test_max_pixels_flag_lowers_and_raises_the_limit(calib, tmp_path, capsys, monkeypatch):
    from panocal.cli import main

    monkeypatch.chdir(tmp_path)
    cv2.imwrite(str(tmp_path / "a.png"), _image())
    assert main(["unwarp", "--calib", str(calib), "a.png", "-o", "out", "--max-pixels", "1000"]) == 1
    lines = capsys.readouterr().err.splitlines()
    assert any("a.png: the PNG declares 320x320 px" in ln and "--max-pixels 102400" in ln for ln in lines), lines
    assert main(["unwarp", "--calib", str(calib), "a.png", "-o", "out", "--max-pixels", "102400"]) == 0
    assert (tmp_path / "out" / "a_equirect.png").exists()
    res = run(["unwarp", "--calib", calib, "a.png", "-o", "out", "--max-pixels", "nan"], tmp_path)
    lines = assert_clean(res)
    assert res.returncode == 1 and lines == ["panocal: --max-pixels: expected a pixel count between 1 and 1e12 "
                                             "such as 100M or 250000000, got 'nan'"]


def test_unwarp_keeps_outputs_of_inputs_with_the_same_name_apart(calib, tmp_path):
    """x/img.png and y/img.png gave one img_equirect.png, reported as 2 of 2: the input tree is
    mirrored under -o, relative to the inputs' common folder."""
    for d, seed in (("x", 1), ("y", 2)):
        (tmp_path / "in" / d).mkdir(parents=True)
        cv2.imwrite(str(tmp_path / "in" / d / "img.png"), _image(seed))
    out = tmp_path / "out"
    res = run(["unwarp", "--calib", calib, "in/x/img.png", "in/y", "--width", "256", "-o", out], tmp_path)
    assert res.returncode == 0, res.stderr
    assert "unwarped 2 of 2" in res.stderr
    written = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert written == ["x/img_equirect.png", "y/img_equirect.png"]
    a, b = (cv2.imread(str(out / d / "img_equirect.png"), cv2.IMREAD_UNCHANGED) for d in ("x", "y"))
    assert not np.array_equal(a, b)
    # one folder of images: outputs directly in -o, as before
    res = run(["unwarp", "--calib", calib, "in/x", "--width", "256", "-o", "flat"], tmp_path)
    assert res.returncode == 0 and (tmp_path / "flat" / "img_equirect.png").exists()
    # the same file twice is unwarped once
    res = run(["unwarp", "--calib", calib, "in/x/img.png", "in/x", "--width", "256", "-o", "twice"], tmp_path)
    assert res.returncode == 0 and "unwarped 1 of 1" in res.stderr


def test_unwarp_refuses_two_inputs_that_would_write_the_same_output_up_front(calib, tmp_path):
    cv2.imwrite(str(tmp_path / "img.png"), _image(1))
    cv2.imwrite(str(tmp_path / "img.tif"), _image(2))
    res = run(["unwarp", "--calib", calib, "img.png", "img.tif", "-o", "out"], tmp_path)
    lines = assert_clean(res)
    assert res.returncode == 1 and len(lines) == 1 and lines[0].startswith("panocal: ")
    assert "img.png" in lines[0] and "img.tif" in lines[0] and "img_equirect" in lines[0]
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_unwarp_skips_images_over_the_limits_and_goes_on(calib, tmp_path, huge_png):
    """An image over OpenCV's own pixel limit (1 gigapixel) aborted the batch with an internal
    error; one over --max-pixels is refused from its header. Both are skipped, one line each, the
    others are written and the exit status says some were skipped."""
    src = tmp_path / "in"
    src.mkdir()
    cv2.imwrite(str(src / "a.png"), _image(1))
    (src / "b_huge.png").write_bytes(huge_png.read_bytes())
    (src / "c_giga.png").write_bytes(crafted_png(40000, 30000, full=False))  # 1.2 gigapixels
    cv2.imwrite(str(src / "d.png"), _image(2))
    for extra in ([], ["--max-pixels", "2G"]):
        out = tmp_path / f"out{len(extra)}"
        res, rss = _measured(["unwarp", "--calib", calib, src, "--width", "256", "-o", out, *extra], tmp_path,
                             tmp_path / "rss")
        lines = assert_clean(res)
        assert res.returncode == 1
        assert sorted(p.name for p in out.iterdir()) == ["a_equirect.png", "d_equirect.png"]
        assert "unwarped 2 of 4 image(s)" in res.stderr and "2 skipped" in res.stderr
        for name in ("b_huge.png", "c_giga.png"):
            assert len([ln for ln in lines if name in ln]) == 1, lines
        if not extra:
            assert any("c_giga.png: the PNG declares 40000x30000 px" in ln and "--max-pixels" in ln for ln in lines)
            assert rss < 1 << 30
        else:
            assert any("c_giga.png: OpenCV cannot decode it" in ln for ln in lines), lines


def test_unwarp_outputs_never_leave_the_output_folder(calib, tmp_path):
    src = tmp_path / "deep" / "a" / "b"
    src.mkdir(parents=True)
    cv2.imwrite(str(src / "x.png"), _image(1))
    cv2.imwrite(str(tmp_path / "deep" / "y.png"), _image(2))
    out = tmp_path / "deep" / "a" / "out"
    res = run(["unwarp", "--calib", calib, "deep/a/b/x.png", "deep/a/../y.png", "--width", "256", "-o",
               "deep/a/out"], tmp_path)
    assert res.returncode == 0, res.stderr
    for p in tmp_path.rglob("*_equirect.png"):
        assert os.path.commonpath([p.resolve(), out.resolve()]) == str(out.resolve()), p
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*.png")) == ["a/b/x_equirect.png",
                                                                                 "y_equirect.png"]


@pytest.mark.parametrize("flag,value", [
    ("--elevation-deg", "nan"), ("--elevation-deg", "inf"), ("--elevation-deg", "91"),
    ("--azimuth-deg", "nan"), ("--azimuth-deg", "1e300"),
    ("--fov-deg", "nan"), ("--fov-deg", "0"), ("--fov-deg", "180"), ("--fov-deg", "-inf"),
    ("--width", "0"), ("--width", "1"), ("--width", "10000000"), ("--height", "-3"), ("--height", "9999999"),
])
def test_unwarp_refuses_absurd_numeric_flags_in_one_line(calib, tmp_path, flag, value, capsys, monkeypatch):
    from panocal.cli import main

    monkeypatch.chdir(tmp_path)
    cv2.imwrite(str(tmp_path / "a.png"), _image())
    assert main(["unwarp", "--calib", str(calib), "a.png", "--projection", "perspective", f"{flag}={value}",
                 "-o", "out"]) == 1
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "internal error" not in lines[0], lines
    assert lines[0].startswith(f"panocal: {flag}: ") and (value in lines[0] or f"{float(value)!r}" in lines[0])
    assert not (tmp_path / "out").exists()


def test_unwarp_elevation_nan_through_the_cli_writes_nothing(calib, tmp_path):
    """``--elevation-deg nan`` wrote an all-black image with exit status 0."""
    cv2.imwrite(str(tmp_path / "a.png"), _image())
    res = run(["unwarp", "--calib", calib, "a.png", "--projection", "perspective", "--elevation-deg", "nan",
               "-o", "out"], tmp_path)
    lines = assert_clean(res)
    assert res.returncode == 1 and lines == ["panocal: --elevation-deg: must be a number of degrees in [-90, 90], "
                                             "got nan"]
    assert not (tmp_path / "out").exists()


def test_unwarp_an_image_of_the_wrong_size_is_skipped_with_its_size(calib, tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), _image())
    cv2.imwrite(str(tmp_path / "small.png"), _image()[:100, :100])
    res = run(["unwarp", "--calib", calib, "a.png", "small.png", "--width", "256", "-o", "out"], tmp_path)
    lines = assert_clean(res)
    assert res.returncode == 1 and any("small.png: image is 100x100 px" in ln for ln in lines)
    assert (tmp_path / "out" / "a_equirect.png").exists()


def test_unwarp_output_folder_that_is_a_file_is_one_line(calib, tmp_path, capsys, monkeypatch):
    from panocal.cli import main

    monkeypatch.chdir(tmp_path)
    cv2.imwrite(str(tmp_path / "a.png"), _image())
    (tmp_path / "taken").write_text("keep me")
    assert main(["unwarp", "--calib", str(calib), "a.png", "-o", "taken"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == "panocal: -o taken: exists and is not a folder"
    assert (tmp_path / "taken").read_text() == "keep me"


@pytest.mark.parametrize("flag,value", [
    ("--mirror-b", "nan"), ("--mirror-b", "1e300"), ("--mirror-a", "-0.01"), ("--mirror-e", "inf"),
    ("--rim-radius", "0"), ("--mirror-ratio", "nan"), ("--mirror-ratio", "1e9"),
])
def test_calibrate_refuses_absurd_mirror_flags_naming_the_flag(tmp_path, flag, value, capsys, monkeypatch):
    """``--mirror-b 1e300`` was accepted, and nan was refused as "mirror prior: b ..." without the flag."""
    from panocal.cli import main

    monkeypatch.chdir(tmp_path)
    cv2.imwrite(str(tmp_path / "a.png"), _image())
    assert main(["calibrate", "--board", "checkerboard:9x6:0.06", "a.png", "-o", "c.json", f"{flag}={value}"]) == 1
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"panocal: {flag}: "), lines
    assert "internal error" not in lines[0]
    assert not (tmp_path / "c.json").exists()


def test_jpeg_with_stray_bytes_before_a_marker_is_still_read(tmp_path):
    """libjpeg skips stray bytes before a marker (with a warning); the header reader must too, or
    it would refuse files OpenCV reads."""
    from panocal.io.images import image_size_from_header, read_image

    ok, buf = cv2.imencode(".jpg", _image())
    data = buf.tobytes()
    k = data.index(b"\xff\xdb")  # the first quantisation table
    (tmp_path / "stray.jpg").write_bytes(data[:k] + b"\x00\x13\x37" + data[k:])
    assert image_size_from_header(tmp_path / "stray.jpg")[:2] == (SIZE, SIZE)
    assert read_image(tmp_path / "stray.jpg").shape == (SIZE, SIZE)


def test_a_file_far_larger_than_its_declared_image_is_not_read_whole(tmp_path):
    """A header declaring 2x2 px followed by endless bytes (a FIFO, a crafted file) was read into
    memory whole before decoding: reading stops past what such an image can hold."""
    from panocal.io.images import ImageError, read_image

    p = tmp_path / "tiny_but_long.png"
    with open(p, "wb") as f:
        f.write(crafted_png(2, 2, full=False)[:-12])  # no IEND: the junk follows the IDAT
        f.write(bytes(17 << 20))
    with pytest.raises(ImageError, match=r"tiny_but_long.png: cannot read image \(the file holds more than "
                                         r"\d+ bytes, more than a 2x2 px image can\)"):
        read_image(p)


def test_a_fifo_of_endless_bytes_after_a_small_header_stops_at_the_limit(tmp_path):
    import threading

    from panocal.io.images import ImageError, read_image

    fifo = tmp_path / "endless.png"
    os.mkfifo(fifo)
    stop = threading.Event()

    def feed():
        try:
            with open(fifo, "wb") as f:
                f.write(crafted_png(2, 2, full=False)[:-12])
                while not stop.is_set():
                    f.write(bytes(1 << 20))
        except (BrokenPipeError, OSError):
            pass

    t = threading.Thread(target=feed, daemon=True)
    t.start()
    try:
        with pytest.raises(ImageError, match="endless.png: cannot read image \\(the file holds more than"):
            read_image(fifo)
    finally:
        stop.set()
        t.join(timeout=10)


def test_a_raw_file_is_refused_from_its_header_over_the_pixel_limit():
    """RAW stills: LibRaw's identify gives the sensor size before anything is unpacked; over the
    limit is one RawFileError naming the file and the flag, under it decodes as before."""
    from panocal.capture.raw import RawFileError, decode_raw
    from panocal.testing import FIXTURES

    dng = FIXTURES / "raw" / "flat_patches.dng"
    img, _ = decode_raw(dng, "grey")
    with pytest.raises(RawFileError, match=r"flat_patches\.dng: .*over the limit of 100 pixels.*--max-pixels"):
        decode_raw(dng, "grey", max_pixels=100)
    assert decode_raw(dng, "grey", max_pixels=img.size)[0].shape == img.shape
