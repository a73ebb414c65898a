"""Recorded sessions as ROS 2 users read them (issue 14, item 5): the MCAP profile is ``ros2``, log
times and header stamps are on the wall clock (the monotonic clock stays in the set records), and a
session with calibrations publishes ``sensor_msgs/msg/CameraInfo`` per image (Mei's unified model)
and the rig's ``tf2_msgs/msg/TFMessage`` on ``/tf_static``, read back with two independent ROS 2
decoders (mcap-ros2-support and rosbags)."""

from __future__ import annotations

import json
import struct
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import panocal.session as S
from panocal.io.calibfile import Calibration, save_calibration
from panocal.models import HyperbolicCamera
from panocal.session import (CaptureSet, Frame, SessionReader, SessionWriter, monotonic_ns, repair_session,
                             verify_session)

CAMS = ("a", "b", "c")
SHAPE = (48, 64)  # (H, W) px


def make_set(i: int, t_ns: int) -> CaptureSet:
    rng = np.random.default_rng(i)
    frames = {c: Frame(rng.integers(0, 256, SHAPE, dtype=np.uint8), c, t_ns + 1000 * k, 10 * i + k)
              for k, c in enumerate(CAMS)}
    return CaptureSet.from_frames(i, frames, CAMS, trigger=i)


def rotation(axis, angle) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle).as_matrix()


#: two calibrated cameras (a: ideal, b: with lens distortion); c has none
MODELS = {
    "a": HyperbolicCamera(a=0.015, b=0.0125, f=60.0, cx=31.5, cy=23.5),
    "b": HyperbolicCamera(a=0.02, b=0.015, f=55.0, cx=32.2, cy=24.1, distortion=(-0.05, 0.01, 0.002, -0.001)),
}
POSES = {"a": (rotation([0, 0, 1], 0.0), [0.1, 0.2, 0.3]),
         "b": (rotation([1, 2, 0.5], 2.5), [-0.1, 0.05, -0.3])}


def T_of(c: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = POSES[c][0], POSES[c][1]
    return T


@pytest.fixture
def calibs(tmp_path) -> dict[str, Path]:
    out = {}
    for c, m in MODELS.items():
        out[c] = save_calibration(tmp_path / f"{c}.json", Calibration(model=m, camera_name=c, image_size=SHAPE[::-1],
                                                                       T_rig_cam=T_of(c)))
    return out


def record(path: Path, n: int = 3, **kw) -> tuple[list[CaptureSet], int, int]:
    """A session of ``n`` sets stamped now (host monotonic clock); returns the sets and the wall
    clock (ns) before and after the take."""
    before = time.time_ns()
    sets = []
    with SessionWriter(path, cameras=CAMS, **kw) as w:
        for i in range(n):
            cs = make_set(i, monotonic_ns())
            w.write_set(cs)
            sets.append(cs)
    return sets, before, time.time_ns()


def segments(path: Path) -> list[Path]:
    return sorted((path / "segments").glob("*.mcap"))


# ---- profile and clocks ----------------------------------------------------------------------

def test_profile_is_ros2_and_log_times_are_wall_clock(tmp_path):
    """The file says ``ros2``; its log and publish times and the images' header stamps are the take's
    wall-clock time (not seconds since boot); the set records keep the monotonic clock, and the
    reader gives the original timestamps back."""
    from mcap.reader import make_reader

    sets, before, after = record(tmp_path / "s", 3)
    with open(segments(tmp_path / "s")[0], "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        stats = reader.get_summary().statistics
        assert before <= stats.message_start_time <= stats.message_end_time <= after
        n = 0
        for _schema, channel, msg in reader.iter_messages():
            assert before <= msg.log_time <= after and before <= msg.publish_time <= after
            if channel.topic.endswith("/image"):
                img = S.decode_image(msg.data)
                assert img.stamp_ns == msg.publish_time
                cam = channel.topic.split("/")[1]
                # the stamp is the frame's capture time: the frames' spacing is kept exactly
                assert img.stamp_ns - msg.log_time == sets[msg.sequence].frames[cam].timestamp_ns - sets[msg.sequence].timestamp_ns
                n += 1
            elif channel.topic == S.SET_TOPIC:
                rec = json.loads(S.set_record_json(msg.data))
                assert rec["timestamp_ns"] == sets[rec["index"]].timestamp_ns  # monotonic, as recorded
        assert n == 9
        for a in reader.iter_attachments():
            assert before <= a.log_time <= after
    r = SessionReader(tmp_path / "s")
    assert [cs.timestamp_ns for cs in r] == [cs.timestamp_ns for cs in sets]
    assert r.read_set(1).frames["b"].timestamp_ns == sets[1].frames["b"].timestamp_ns


def test_repair_keeps_the_wall_clock(tmp_path):
    """A repaired session's rewritten sets get the same wall-clock times (the clock pair is kept)."""
    from mcap.reader import make_reader

    def times(p):
        with open(segments(p)[0], "rb") as f:
            return sorted((m.log_time, m.publish_time) for _s, _c, m in make_reader(f).iter_messages())

    record(tmp_path / "s", 3)
    want = times(tmp_path / "s")
    seg = segments(tmp_path / "s")[0]
    data = bytearray(seg.read_bytes())
    data[-20] ^= 0xFF  # damage the footer: the segment is rewritten, set by set
    seg.write_bytes(bytes(data))
    rep = repair_session(tmp_path / "s", discard_original=True)
    assert rep.rewritten and rep.salvaged == [0, 1, 2]
    assert times(tmp_path / "s") == want


# ---- CameraInfo and /tf_static ----------------------------------------------------------------

def project_via_ros(info, transform, p_rig: np.ndarray) -> np.ndarray:
    """Pixels of rig points (N, 3) as a ROS 2 user computes them: tf (rig -> camera frame) and the
    CameraInfo's unified model through cv2.omnidir."""
    import cv2
    from scipy.spatial.transform import Rotation

    t = transform.translation
    q = transform.rotation
    R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    p_cam = (p_rig - [t.x, t.y, t.z]) @ R  # R.T @ (p - t), row-wise
    assert info.distortion_model == "mei"
    xi, k1, k2, p1, p2 = info.d
    K = np.array(info.k, float).reshape(3, 3)
    px, _ = cv2.omnidir.projectPoints(p_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, float(xi),
                                      np.array([[k1, k2, p1, p2]]))
    return px.reshape(-1, 2)


def test_camera_info_and_tf_static_decode_with_mcap_ros2(tmp_path, calibs):
    """mcap-ros2-support decodes one CameraInfo per image of a calibrated camera, stamped and framed
    as the image, and one /tf_static per segment with a rig -> camera transform per calibrated
    camera; with them, cv2.omnidir projects rig points to the pixels panocal's models give."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    sets, before, after = record(tmp_path / "s", 4, calibrations=calibs, segment_sets=2)
    assert len(segments(tmp_path / "s")) == 2
    rng = np.random.default_rng(0)
    for seg in segments(tmp_path / "s"):
        with open(seg, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            stamps, infos, tfs = {}, {}, []
            for schema, channel, msg, ros in reader.iter_decoded_messages(
                    topics=["/a/image", "/b/image", "/c/image", "/a/camera_info", "/b/camera_info", "/c/camera_info",
                            "/tf_static"]):
                if channel.topic == "/tf_static":
                    assert schema.name == "tf2_msgs/msg/TFMessage"
                    tfs.append(ros)
                    continue
                cam, kind = channel.topic.split("/")[1:]
                stamp = ros.header.stamp.sec * 10**9 + ros.header.stamp.nanosec
                assert ros.header.frame_id == cam and before <= stamp <= after
                if kind == "image":
                    stamps[cam, msg.sequence] = stamp
                else:
                    assert schema.name == "sensor_msgs/msg/CameraInfo"
                    assert (ros.height, ros.width) == SHAPE and list(ros.r) == [1, 0, 0, 0, 1, 0, 0, 0, 1]
                    assert ros.roi.do_rectify is False and ros.binning_x == 0
                    infos[cam, msg.sequence] = (stamp, ros)
            assert set(infos) == {(c, i) for c, i in stamps if c in calibs}  # one per calibrated image
            assert all(stamps[key] == stamp for key, (stamp, _) in infos.items())
            (tf,) = tfs
            assert sorted((t.header.frame_id, t.child_frame_id) for t in tf.transforms) == [("rig", "a"), ("rig", "b")]
            for t in tf.transforms:
                cam = t.child_frame_id
                info = next(ros for (c, _), (_, ros) in infos.items() if c == cam)
                # points around the camera, in directions its mirror images
                d = rng.normal(size=(200, 3))
                d[:, 2] = np.abs(d[:, 2]) * 0.6 + 0.2
                p_mirror = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.5, 3.0, (200, 1))
                want = MODELS[cam].project(p_mirror, check=False)
                p_rig = p_mirror @ POSES[cam][0].T + POSES[cam][1]
                got = project_via_ros(info, t.transform, p_rig)
                ok = np.isfinite(want).all(axis=1)
                assert ok.sum() > 150
                np.testing.assert_allclose(got[ok], want[ok], atol=1e-6)


def test_rosbags_reads_images_camera_infos_and_tf_static(tmp_path, calibs):
    """rosbags (an independent ROS 2 bag library) opens each segment as a ros2 MCAP bag, and its
    type store deserialises the images, camera infos and static transforms; /tf_static is offered
    transient-local, as rosbag2 records it."""
    pytest.importorskip("rosbags")
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    sets, before, after = record(tmp_path / "s", 3, calibrations=calibs)
    (seg,) = segments(tmp_path / "s")
    with Reader(seg) as bag:
        assert before <= bag.start_time <= bag.end_time <= after + 1
        tf_conn = next(c for c in bag.connections if c.topic == "/tf_static")
        assert tf_conn.ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
    with AnyReader([seg], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as bag:
        types = {c.topic: c.msgtype for c in bag.connections}
        assert types["/a/image"] == "sensor_msgs/msg/Image" and types["/a/camera_info"] == "sensor_msgs/msg/CameraInfo"
        assert types["/tf_static"] == "tf2_msgs/msg/TFMessage" and "/c/camera_info" not in types
        got: dict[str, list] = {}
        for conn, log_time, raw in bag.messages():
            assert before <= log_time <= after
            if conn.topic == S.SET_TOPIC:
                continue
            got.setdefault(conn.topic, []).append(bag.deserialize(raw, conn.msgtype))
    assert len(got["/b/image"]) == 3 and len(got["/a/camera_info"]) == 3 and len(got["/tf_static"]) == 1
    for i, img in enumerate(got["/c/image"]):
        np.testing.assert_array_equal(img.data.reshape(SHAPE), sets[i].frames["c"].image)
    info = got["/b/camera_info"][0]
    want = S.camera_info(MODELS["b"], SHAPE[1], SHAPE[0])
    assert info.distortion_model == "mei"
    np.testing.assert_allclose(info.d, want["d"]) and np.testing.assert_allclose(info.k, want["k"])
    np.testing.assert_allclose(info.p, want["p"])
    tf = {t.child_frame_id: t.transform for t in got["/tf_static"][0].transforms}
    np.testing.assert_allclose([tf["b"].translation.x, tf["b"].translation.y, tf["b"].translation.z], POSES["b"][1])


@pytest.mark.parametrize("with_d", [True, False])
def test_cdr_matches_independent_encoder(with_d):
    """CameraInfo and TFMessage are byte for byte what mcap-ros2-support encodes from the same
    (real ROS 2) schemas, so the CDR alignment of the strings and float64 arrays is right."""
    dyn = pytest.importorskip("mcap_ros2._dynamic")
    info = S.camera_info(MODELS["b"], 64, 48)
    if not with_d:
        info["d"] = []
    ours = S.encode_camera_info(info, "cam_b1", 12_345_678_901)
    enc = dyn.serialize_dynamic("sensor_msgs/msg/CameraInfo", S.CAMERA_INFO_SCHEMA)["sensor_msgs/msg/CameraInfo"]
    stamp = {"sec": 12, "nanosec": 345_678_901}
    theirs = enc({"header": {"stamp": stamp, "frame_id": "cam_b1"}, "height": 48, "width": 64,
                  "distortion_model": "mei", "d": info["d"], "k": info["k"], "r": info["r"], "p": info["p"],
                  "binning_x": 0, "binning_y": 0,
                  "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}})
    assert ours == bytes(theirs)
    tfs = [("rig", c, *S.rig_transform(T_of(c))) for c in ("a", "b")][: 2 if with_d else 1]
    ours = S.encode_tf_message(tfs, 12_345_678_901)
    enc = dyn.serialize_dynamic("tf2_msgs/msg/TFMessage", S.TF_SCHEMA)["tf2_msgs/msg/TFMessage"]
    theirs = enc({"transforms": [{"header": {"stamp": stamp, "frame_id": p}, "child_frame_id": c,
                                  "transform": {"translation": dict(zip("xyz", t)), "rotation": dict(zip("xyzw", q))}}
                                 for p, c, t, q in tfs]})
    assert ours == bytes(theirs)


def test_schemas_are_the_ros2_definitions():
    """The message definitions have the fields of the real ROS 2 types (as rosbags' own Humble type
    store generates them for rosbag2), dependencies included."""
    pytest.importorskip("rosbags")
    from rosbags.typesys import Stores, get_typestore

    def fields(text):
        return [ln.split()[:2] for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]

    ts = get_typestore(Stores.ROS2_HUMBLE)
    for name, ours in (("sensor_msgs/msg/Image", S.IMAGE_SCHEMA), ("sensor_msgs/msg/CameraInfo", S.CAMERA_INFO_SCHEMA),
                       ("tf2_msgs/msg/TFMessage", S.TF_SCHEMA)):
        theirs, _ = ts.generate_msgdef(name, ros_version=2)
        assert fields(ours) == fields(theirs), name


# ---- what is not there, and damage --------------------------------------------------------------

def test_no_camera_info_without_a_usable_calibration(tmp_path):
    """A calibration file that is not a panocal calibration is kept, but gives no camera info and no
    transform; a calibration without a rig pose gives a camera info and no /tf_static; a calibration
    of another image size gives no camera info for that image."""
    from mcap.reader import make_reader

    (tmp_path / "x.json").write_text(json.dumps({"camera_name": "a"}))
    save_calibration(tmp_path / "b.json", Calibration(model=MODELS["b"], camera_name="b"))
    save_calibration(tmp_path / "c.json", Calibration(model=MODELS["a"], camera_name="c", image_size=(100, 80)))
    record(tmp_path / "s", 2, calibrations={"a": tmp_path / "x.json", "b": tmp_path / "b.json", "c": tmp_path / "c.json"})
    with open(segments(tmp_path / "s")[0], "rb") as f:
        topics = [c.topic for _s, c, _m in make_reader(f).iter_messages()]
    assert topics.count("/b/camera_info") == 2
    assert not {"/a/camera_info", "/c/camera_info", "/tf_static"} & set(topics)
    assert (tmp_path / "s" / "calib" / "a.json").read_bytes() == (tmp_path / "x.json").read_bytes()


def _walk(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, record length, channel of the chunk's message or -1) of each top-level record."""
    out, pos = [], 8
    while pos < len(data):
        op, ln = struct.unpack_from("<BQ", data, pos)
        ch = -1
        if op == 0x06:
            clen = struct.unpack_from("<I", data, pos + 9 + 28)[0]
            ch = struct.unpack_from("<H", data, pos + 9 + 32 + clen + 8 + 9)[0]
        out.append((pos, ln, ch))
        if op == 0x02:
            break
        pos += 9 + ln
    return out


def test_damaged_camera_info_and_tf_chunks_lose_no_set(tmp_path, calibs):
    """A pristine session with camera infos and transforms verifies clean; a flipped byte in the
    record header of a camera-info or /tf_static chunk (or its message index) costs no set: repair
    keeps all of them with their pixels, and the repaired session has its ROS 2 messages again."""
    from mcap.reader import make_reader

    src = tmp_path / "src"
    sets, _, _ = record(src, 3, calibrations=calibs)
    assert verify_session(src).ok, verify_session(src).problems
    seg_rel = Path("segments") / "000000.mcap"
    pristine = (src / seg_rel).read_bytes()
    n = len(CAMS)
    ros_channels = {n + 2, n + 3, 2 * n + 2}  # a's and b's camera info, /tf_static
    walk = _walk(pristine)
    targets = []
    for k, (pos, _ln, ch) in enumerate(walk):
        if ch in ros_channels:
            targets += [pos, pos + 1, walk[k + 1][0]]  # the chunk's opcode and length, its message index
    assert len(targets) >= 3 * 7
    import shutil

    for at in targets[:: max(1, len(targets) // 12)]:
        work = tmp_path / "work"
        shutil.rmtree(work, ignore_errors=True)
        shutil.copytree(src, work)
        data = bytearray(pristine)
        data[at] ^= 0xFF
        (work / seg_rel).write_bytes(bytes(data))
        repair_session(work, discard_original=True)
        got = list(SessionReader(work))
        assert [cs.index for cs in got] == [0, 1, 2], at
        for cs, want in zip(got, sets):
            for c in CAMS:
                np.testing.assert_array_equal(cs.frames[c].image, want.frames[c].image)
        assert verify_session(work).ok
        with open(work / seg_rel, "rb") as f:
            topics = [c.topic for _s, c, _m in make_reader(f).iter_messages()]
        assert topics.count("/a/camera_info") == 3 and topics.count("/tf_static") == 1, at


# ---- through the CLI ----------------------------------------------------------------------------

def test_capture_cli_session_reads_as_ros2(tmp_path):
    """``panocal capture --driver synthetic --calib ...`` (the installed console script) records a
    session that rosbags reads as ROS 2: profile ros2, images and camera infos of each camera, the
    rig's transforms, log times at the time of the take."""
    pytest.importorskip("rosbags")
    import subprocess

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    files = []
    for k, c in enumerate("abcd"):
        T = np.eye(4)
        T[:3, 3] = [0.1 * k, 0.0, 0.05]
        files.append(str(save_calibration(tmp_path / f"{c}.json", Calibration(
            model=HyperbolicCamera(a=0.015, b=0.0125, f=80.0, cx=63.5, cy=63.5), camera_name=c, T_rig_cam=T))))
    before = time.time_ns()
    exe = str(Path(sys.executable).parent / "panocal")
    p = subprocess.run([exe, "capture", "--rig", "vertical-square", "--driver", "synthetic", "--sets", "3",
                        "--size", "128", "-o", "take", "--force", "--calib", *files], cwd=tmp_path, capture_output=True,
                       text=True, timeout=120)
    after = time.time_ns()
    assert p.returncode == 0, p.stderr
    segs = sorted((tmp_path / "take" / "segments").glob("*.mcap"))
    with AnyReader(segs, default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as bag:
        counts: dict[str, int] = {}
        for conn, log_time, raw in bag.messages():
            assert before <= log_time <= after
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == "/tf_static":
                tf = bag.deserialize(raw, conn.msgtype)
                assert sorted(t.child_frame_id for t in tf.transforms) == list("abcd")
    for c in "abcd":
        assert counts[f"/{c}/image"] == counts[f"/{c}/camera_info"] == 3
    assert counts["/tf_static"] == len(segs)
