"""Recorded capture sessions that survive a crash: MCAP segments, a manifest, the rig's files
(``panocal.session``, the offline file format: no capture driver is imported to read or write one).

A session is a folder::

    SESSION/
      manifest.json          what the session holds: format version, cameras, status, and for each
                             segment its file, bytes and crc32, and for each set its segment,
                             complete flag and timestamps; replaced atomically after every set
      rig.toml               copy of the rig layout (when one was given)
      calib/<camera>.json    copies of the cameras' calibrations (when given)
      segments/000000.mcap   the images and the set records, in MCAP files of at most
      segments/000001.mcap   ``segment_sets`` sets or ``segment_bytes`` bytes each
      ...

Why this layout
---------------
* **MCAP with the ``ros2`` profile, so ROS 2 tools and Foxglove read it** (``rosbags``,
  ``mcap-ros2-support``; both in the tests). Every channel is CDR with a ``ros2msg``
  schema, the real ROS 2 definitions with their dependencies concatenated as rosbag2 writes them:

  - ``/<camera>/image``: ``sensor_msgs/msg/Image``, ``frame_id`` the camera's name;
  - ``/<camera>/camera_info``: ``sensor_msgs/msg/CameraInfo``, one per image (same stamp and
    frame), for each camera whose calibration is a central hyperbolic model of that image size:
    Mei's unified model, ``distortion_model = "mei"``, ``d = [xi, k1, k2, p1, p2]``,
    ``k = [fx, 0, cx, 0, fy, cy, 0, 0, 1]`` with ``fy = -fx`` (see :func:`camera_info` for exactly
    what the fields hold and why);
  - ``/tf_static``: ``tf2_msgs/msg/TFMessage``, once at the start of every segment (before its first
    set, offered transient-local like rosbag2 records it): parent ``rig``, one child per camera whose
    calibration has ``T_rig_cam`` (:func:`rig_transform`);
  - ``/panocal/set``: the per-set record (index, time, skew, trigger, drops, missing cameras, the
    frames' timestamps, sequence numbers, metadata and crc32) as JSON text in a
    ``std_msgs/msg/String`` (its JSON schema is in the channel's metadata), written *after* the set's
    images and camera infos: a set is complete exactly when its set record is there.

  **Clocks.** Log times, publish times and header stamps are on the wall clock (ns since 1970,
  UTC), so tools show the date of the take: ``wall = created_unix_ns + (monotonic -
  created_monotonic_ns)``, through the pair of clock readings taken when the session was created
  (in the manifest's ``clock`` and the segment's ``panocal.session`` metadata; repair keeps it).
  A message's log time is its set's time, an image's header stamp and publish time its frame's
  capture time. The host monotonic clock the capture works in stays in the set records
  (``timestamp_ns`` of the set and of each frame) and in the manifest, and is what
  :class:`SessionReader` gives back. Every segment also carries the rig layout and calibrations as
  attachments and the session's description as a metadata record, so a lone segment explains
  itself. (Sessions written before the ``ros2`` profile, with JSON set records and monotonic log
  times, still read.)
* **Crash safety by construction.** Each image is its own MCAP chunk (with its CRC), the set record
  another; after every set the segment is fsync'd, so everything written is readable by a stream
  reader even though the footer (summary, indexes) only comes when the segment is closed. A writer
  killed mid-set leaves a readable prefix and a torn tail that the readers recognise and
  :func:`repair_session` cuts off. On a full disk the set being written is cut off the file
  (``ftruncate``) and a small reserve file is released so the footer and the manifest still fit.
* **Segments** bound the loss from a damaged file, keep each file below file-system limits, and
  let tools open a part of a long session; finished segments are never written again.
* **The manifest** is the fast index (``panocal session info`` reads nothing else) and the record
  of how the session ended (``complete``, ``interrupted``, ``device-lost``, ``disk-full``,
  ``failed``; ``recording`` while it is written, so a session whose writer died says so). It is
  written to a temporary file, fsync'd and renamed over the old one, so it is always whole; it may
  lag the segments by one set after a crash, and :func:`repair_session` rebuilds it from them.
* **Integrity**: the crc32 of every image's bytes is computed once while writing (it also gives
  the chunk CRC and the segment's running crc32 without a second pass) and stored in the set
  record, so :func:`verify_session` names the set and camera of a damaged image.
* **Damage costs only what it touches.** The readers trust a record's length only when the record's
  own length fields agree with it; at a damaged record they resynchronise on the next sound chunk
  (one holding a message and followed by its message index), so a flipped header byte loses at most
  the set it is in. :func:`repair_session` never destroys its input: it builds the repaired files
  beside the session, verifies them, swaps them in (journalled, so a killed repair is finished by the
  next) and keeps every file it replaced as ``<file>.orig``. Every name and number read from a
  manifest or a set record is checked (camera names with :func:`panocal.io.names.check_name`)
  before it is used.
* **Speed**: images are written straight from the array's buffer (``writev`` of the small MCAP/CDR
  headers and a memoryview of the pixels; no copy into a chunk buffer, which mcap's own Writer
  would make several times), each image's crc32 is computed by a worker thread while its pixels
  are written (zlib-ng's vectorised crc32, :func:`crc32`; the chunk CRC is filled in once known),
  write-back of each image is started at once (``sync_file_range`` on Linux) so the disk works
  while the next one is handed over, and the manifest is written while the segment is fsync'd
  (renamed in once both are on disk). Little CPU beyond the kernel's copies, so a competing load
  (a live view) slows recording little: ``bench/record.py`` measures it.

The API::

    with SessionWriter("run1", cameras=["a", "b"], rig_layout="rig.toml",
                       calibrations={"a": "a.json", "b": "b.json"}) as w:
        for cs in capture_sets:          # panocal.session.CaptureSet
            w.write_set(cs)              # durable when it returns; DiskFullError on a full disk
    # leaving the block: close("complete"), or "disk-full" / "interrupted" / "device-lost" /
    # "failed" after an exception
    r = SessionReader("run1"); cs = r.read_set(0)      # frames with the original arrays
    verify_session("run1").problems                    # one line each, naming file, set, camera
    repair_session("run1"); export_session("run1", "out")

While a session is written its folder also holds ``.reserve``, a file of a few MiB released to
make room for closing when the disk fills up, and the writer holds an advisory lock (``flock``) on
the folder, so that :func:`repair_session` refuses a session that is still being recorded.

The package
-----------
- :mod:`~panocal.session.frames`: :class:`Frame` and :class:`CaptureSet`, what a session records;
- :mod:`~panocal.session.format`: constants, ROS 2 schemas, errors, crc32 (and its combination),
  MCAP record helpers;
- :mod:`~panocal.session.cdr`: the CDR codecs (Image, CameraInfo, TFMessage, String);
- :mod:`~panocal.session.files`: ``writev``, early write-back, folder fsync, the session lock;
- :mod:`~panocal.session.writer`: :class:`SessionWriter` (segments, per-set fsync, the manifest);
- :mod:`~panocal.session.checks`, :mod:`~panocal.session.manifest`: every value read checked;
- :mod:`~panocal.session.scan`: the segment scanner (framing, resynchronisation at damage);
- :mod:`~panocal.session.reader`, :mod:`~panocal.session.verify`, :mod:`~panocal.session.repair`,
  :mod:`~panocal.session.export`.
"""

from __future__ import annotations

import importlib

#: the public names, by the module each lives in: imported on first use (PEP 562, ``__getattr__``),
#: so that a command which only checks whether a path is a session (``panocal calibrate``) does not
#: import MCAP, the writer, repair and export (about 50 ms)
_NAMES = {
    "panocal.session.cdr": ("RosImage", "camera_info", "decode_image", "encode_camera_info", "encode_image",
                            "encode_string", "encode_tf_message", "image_encoding", "rig_transform",
                            "set_record_json"),
    "panocal.session.export": ("ExportReport", "export_session"),
    "panocal.session.format": ("CAMERA_INFO_SCHEMA", "FORMAT_NAME", "FORMAT_VERSION", "IMAGE_SCHEMA", "MANIFEST",
                               "RECORDING", "REPAIR_BACKUP", "REPAIR_TMP", "RESERVE", "RIG_FRAME", "SEGMENTS",
                               "SET_TOPIC", "STATUSES", "STRING_SCHEMA", "TF_SCHEMA", "TF_STATIC_TOPIC",
                               "DiskFullError", "SessionError", "crc32", "crc32_combine"),
    "panocal.session.frames": ("CaptureSet", "Frame", "monotonic_ns"),
    "panocal.session.manifest": ("session_id",),
    "panocal.session.reader": ("SessionReader",),
    "panocal.session.repair": ("RepairReport", "repair_session"),
    "panocal.session.verify": ("VerifyReport", "number_ranges", "verify_session"),
    "panocal.session.writer": ("SessionWriter",),
}
_WHERE = {name: module for module, names in _NAMES.items() for name in names}

__all__ = list(_WHERE)


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'panocal.session' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
