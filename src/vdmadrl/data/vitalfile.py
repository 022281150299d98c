"""VitalDB's ``.vital`` file format: a fast writer (numeric tracks), the header reader and
the checks that tell an empty, foreign, corrupt or truncated case file apart.

The vitaldb package writes ``.vital`` files one record at a time through Python ``struct``
calls and compresses them at gzip level 9, which takes about 1.5 s for a three-hour case.
:func:`write_vital` builds the same byte layout with numpy structured arrays and compresses
it in one gzip pass, so files read back through ``vitaldb.VitalFile(path)`` exactly as if
they had been written by ``VitalFile().add_track(...); vf.to_vital(path)``: same devices,
track names, units, display limits, colours, record times and float32 values, same record
order and track order.

Format (vitaldb 1.7.2, ``VitalFile.to_vital`` / ``load_vital``; all little endian, the whole
file gzip-compressed):

* header: ``b"VITA"``, u32 version 3, u16 header length 27, i16 ``dgmt`` (UTC minus local
  time in minutes), u32 instance id 0, u32 program version 0, f64 ``dtstart``, f64
  ``dtend`` (unix seconds), u8 packed flag 1;
* packets ``u8 type, u32 length, payload``:

  - type 9, device info: u32 did, str type, str name, str port;
  - type 0, track info: u16 tid, u8 type (2 = numeric), u8 fmt (1 = float32), str name,
    str unit, f32 mindisp, f32 maxdisp, u32 colour, f32 srate, f64 gain, f64 offset,
    u8 montype, u32 did, u32 bytes of this track's records, f64 first and f64 last record
    time;
  - type 1, record: u16 info length 10, f64 time, u16 tid, f32 value (21 bytes per record);
  - type 6, command 5 (track display order): u8 5, u16 count, u16 tids.

  A ``str`` is u32 byte length + UTF-8 bytes. In the packed layout the records of each
  track are stored together, sorted by time with a stable sort (records with equal times
  keep their input order).

Times: VitalDB's open-dataset files start at 2100-01-01 00:00:00 UTC (:data:`VITALDB_DTSTART`)
and that instant is ``casestart`` = 0 of the clinical table, so a record at ``t_s`` seconds
from casestart is stored at ``dtstart + t_s``.
"""

from __future__ import annotations

import gzip
import os
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vdmadrl.io import write_bytes

__all__ = [
    "FILE_PROBLEMS",
    "VITALDB_DTSTART",
    "VitalHeader",
    "VitalTrackInfo",
    "file_problem",
    "packed_vital_track_names",
    "read_vital_header",
    "track_color",
    "write_vital",
]

VITALDB_DTSTART: float = 4102444800.0
"""2100-01-01 00:00:00 UTC in unix seconds: ``dtstart`` (= casestart) of VitalDB's open files."""

# The colours vitaldb's ``Track.find_color`` gives a track by its short name (ARGB).
_COLOR_GREEN = 4278255360
_COLOR_RED = 4294901760
_COLOR_SKYBLUE = 4287090426
_COLOR_ORANGE = 4294944000
_COLOR_PINK = 4294951115
_COLOR_YELLOW = 4294967040
_COLOR_WHITE = 0xFFFFFF
_COLOR_BY_NAME: dict[str, int] = {
    **dict.fromkeys(
        ("I", "II", "III", "V", "V1", "V2", "V3", "V4", "V5", "V6", "aVR", "aVL", "aVF",
         "MLII", "DeltaQTc", "HR", "PVC", "QT", "QT-HR", "QTc", "ST-I", "ST-II", "ST-III",
         "ST-V", "PULSE"),
        _COLOR_GREEN,
    ),
    **dict.fromkeys(("ABPSys", "ABPDias", "ABPMean", "PAPSys", "PAPDias", "PAPMean"), _COLOR_RED),
    **dict.fromkeys(("Pleth", "SpO2", "Pulse (SpO2)"), _COLOR_SKYBLUE),
    "CVP": _COLOR_ORANGE,
    **dict.fromkeys(("CO", "CI", "SV", "SVI"), _COLOR_PINK),
    **dict.fromkeys(("Resp", "RR", "RESP"), _COLOR_YELLOW),
}

# One numeric record: packet type 1, packet length 16, info length 10, time, tid, value.
_REC_DTYPE = np.dtype(
    [("ptype", "<u1"), ("plen", "<u4"), ("infolen", "<u2"), ("dt", "<f8"), ("tid", "<u2"),
     ("val", "<f4")]
)
_TYPE_NUM = 2
_FMT_FLOAT = 1


def track_color(track_name: str) -> int:
    """The colour (ARGB u32) vitaldb's ``add_track`` gives a track called ``track_name``.

    ``track_name`` is the part after the device (``"HR"`` of ``"Solar8000/HR"``).
    """
    return _COLOR_BY_NAME.get(track_name, _COLOR_WHITE)


def _pack_str(s: str) -> bytes:
    b = s.encode("utf-8")
    return struct.pack("<L", len(b)) + b


def _packet(ptype: int, payload: bytes) -> bytes:
    return struct.pack("<BL", ptype, len(payload)) + payload


def _split_name(dtname: str) -> tuple[str, str]:
    if not isinstance(dtname, str) or not dtname:
        raise ValueError(f"track names must be non-empty strings, got {dtname!r}")
    if "/" not in dtname:
        return "", dtname
    parts = dtname.split("/")
    if len(parts) != 2 or not parts[0] or not parts[1]:
        raise ValueError(f"track name {dtname!r} must be 'Device/TRACK' (one '/')")
    return parts[0], parts[1]


def write_vital(
    path: str | os.PathLike[str],
    tracks: Mapping[str, tuple[np.ndarray, np.ndarray]],
    *,
    dtstart: float = VITALDB_DTSTART,
    dtend: float | None = None,
    units: Mapping[str, str] | None = None,
    display: Mapping[str, tuple[float, float]] | None = None,
    colors: Mapping[str, int] | None = None,
    dgmt: int = 0,
    compresslevel: int = 1,
) -> Path:
    """Write numeric tracks as a ``.vital`` file that ``vitaldb.VitalFile(path)`` reads back.

    Args:
        path: the output file (conventionally ``<caseid>.vital``); its folder must exist.
        tracks: ``"Device/TRACK"`` -> ``(t_s, values)``, two 1-D arrays of equal length
            ``(n,)``: record times in seconds from ``dtstart`` (repeats and steps back in
            time are allowed; records are stored sorted by time, equal times in input order,
            as vitaldb's packed writer does) and values (stored as float32, as
            ``VitalFile.add_track`` does). Records whose time or value is not finite are
            dropped (VitalDB numeric tracks hold no NaN records). A track left with no
            record is not written, as ``add_track`` ignores empty tracks. Track order is the
            mapping's order; devices are numbered in order of first appearance.
        dtstart: unix time of ``t_s = 0`` (default 2100-01-01 UTC, VitalDB's casestart).
        dtend: unix end time for the header; default the last record time. vitaldb's reader
            takes the header's ``dtstart``/``dtend`` and widens them to cover every record.
        units: ``"Device/TRACK"`` -> unit string (``"mmHg"``); missing tracks get ``""``.
        display: ``"Device/TRACK"`` -> ``(mindisp, maxdisp)``; default ``(0, 0)``.
        colors: ``"Device/TRACK"`` -> ARGB colour; default :func:`track_color`.
        dgmt: UTC minus local time in minutes (0 for VitalDB's anonymised files).
        compresslevel: gzip level 0-9 (vitaldb uses 9; 1 is several times faster and the
            reader does not care).

    Returns:
        The written path.

    Raises:
        ValueError: a malformed track name, time/value arrays of different shapes, or more
            than 65535 tracks.
    """
    path = Path(path)
    units = dict(units or {})
    display = dict(display or {})
    colors = dict(colors or {})
    for name, arg in (("units", units), ("display", display), ("colors", colors)):
        unknown = sorted(set(arg) - set(tracks))
        if unknown:
            raise ValueError(f"{name} names tracks that are not written: {unknown}")
    if len(tracks) > 0xFFFF:
        raise ValueError(f"a .vital file holds at most 65535 tracks, got {len(tracks)}")
    if not 0 <= compresslevel <= 9:
        raise ValueError(f"compresslevel must be 0-9, got {compresslevel}")

    # Records per track, sorted by time the way vitaldb's packed writer sorts them.
    recs: dict[str, np.ndarray] = {}
    dev_ids: dict[str, int] = {}
    for dtname, tv in tracks.items():
        dname, _ = _split_name(dtname)
        try:
            t_s, values = tv
        except (TypeError, ValueError):
            raise ValueError(f"track {dtname!r}: expected a (t_s, values) pair") from None
        t = np.asarray(t_s, dtype=np.float64)
        v = np.asarray(values, dtype=np.float64)
        if t.ndim != 1 or t.shape != v.shape:
            raise ValueError(
                f"track {dtname!r}: t_s and values must be 1-D of equal length, got shapes "
                f"{t.shape} and {v.shape}"
            )
        dt = dtstart + t
        keep = np.isfinite(dt) & np.isfinite(v)
        if not keep.all():
            dt, v = dt[keep], v[keep]
        if dt.size == 0:
            continue
        order = np.argsort(dt, kind="stable")
        rec = np.empty(dt.size, dtype=_REC_DTYPE)
        rec["ptype"] = 1
        rec["plen"] = 16
        rec["infolen"] = 10
        rec["dt"] = dt[order]
        rec["val"] = v[order].astype(np.float32)
        recs[dtname] = rec
        if dname and dname not in dev_ids:
            dev_ids[dname] = len(dev_ids) + 1

    last = max((float(r["dt"][-1]) for r in recs.values()), default=dtstart)
    header = (
        b"VITA"
        + struct.pack("<LH", 3, 27)
        + struct.pack("<hLLddB", dgmt, 0, 0, dtstart, last if dtend is None else dtend, 1)
    )
    parts: list[bytes] = [header]
    for dname, did in dev_ids.items():
        parts.append(_packet(9, struct.pack("<L", did) + _pack_str(dname) + _pack_str(dname)
                             + _pack_str("")))
    for tid, (dtname, rec) in enumerate(recs.items(), start=1):
        dname, tname = _split_name(dtname)
        rec["tid"] = tid
        mindisp, maxdisp = display.get(dtname, (0.0, 0.0))
        info = (
            struct.pack("<HBB", tid, _TYPE_NUM, _FMT_FLOAT)
            + _pack_str(tname)
            + _pack_str(str(units.get(dtname, "")))
            + struct.pack("<ffLfddBLLdd", float(mindisp), float(maxdisp),
                          int(colors.get(dtname, track_color(tname))), 0.0, 1.0, 0.0, 0,
                          dev_ids.get(dname, 0), rec.nbytes, float(rec["dt"][0]),
                          float(rec["dt"][-1]))
        )
        parts.append(_packet(0, info))
    parts.extend(rec.tobytes() for rec in recs.values())
    if recs:
        tids = np.arange(1, len(recs) + 1, dtype="<u2")
        parts.append(_packet(6, struct.pack("<BH", 5, len(recs)) + tids.tobytes()))

    data = gzip.compress(b"".join(parts), compresslevel=compresslevel, mtime=0)
    write_bytes(path, data)  # whole or not at all: a kill mid-write leaves no half file
    return path


# ---------------------------------------------------------------------------------------------
# reading: what a case file's first packets say, and what is wrong with a file
# ---------------------------------------------------------------------------------------------

FILE_PROBLEMS = ("empty", "foreign", "corrupt", "truncated")
"""The kinds of unreadable case file that :func:`file_problem` tells apart."""


def file_problem(path: str | Path) -> tuple[str, str]:
    """What is wrong with the case file ``path``: ``("", "")`` if nothing can be seen.

    Returns ``(kind, message)``, ``kind`` one of :data:`FILE_PROBLEMS`: ``"empty"`` (0 bytes),
    ``"foreign"`` (a ``.vital`` file that is not gzip-compressed or has no ``VITA``
    signature), ``"corrupt"`` (damaged compressed data or checksum) and ``"truncated"``
    (the gzip stream ends early: the end of the file is missing). Only ``.vital`` files are
    decompressed (all of it: about 6 ms for a three-hour case).
    """
    import gzip
    import zlib

    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        return "empty", "empty file (0 bytes)"
    if path.suffix != ".vital":
        return "", ""
    with path.open("rb") as fh:
        if fh.read(2) != b"\x1f\x8b":
            return "foreign", "not a .vital file (not gzip-compressed)"
    try:
        with gzip.open(path, "rb") as f:
            if f.read(4) != b"VITA":
                return "foreign", "not a .vital file (no VITA signature)"
            while f.read(1 << 20):
                pass
    except EOFError:
        return "truncated", f"the compressed stream ends after {size:,} bytes"
    except (OSError, zlib.error) as exc:
        return "corrupt", f"corrupt compressed data ({type(exc).__name__}: {exc})"
    return "", ""


@dataclass(frozen=True)
class VitalTrackInfo:
    """One track-info packet of a ``.vital`` file (times in unix seconds)."""

    name: str
    n_records: int
    t_first: float
    t_last: float


@dataclass(frozen=True)
class VitalHeader:
    """What the first packets of a ``.vital`` file say (times in unix seconds)."""

    dtstart: float
    dtend: float
    infos: list[VitalTrackInfo] | None  # None: not a packed file
    cut: bool  # the stream ends before the first record


_FMT_BYTES = {1: 4, 2: 8, 3: 1, 4: 1, 5: 2, 6: 2, 7: 4, 8: 4}  # vitaldb's FMT_TYPE_LEN


def read_vital_header(path: Path) -> VitalHeader:
    """The header and track infos from the first packets of a ``.vital`` file.

    The ``.vital`` format (vitaldb's ``load_vital``/``to_vital``): a gzip stream with a
    ``VITA`` header whose byte 26 flags a packed file, then packets ``u8 type, u32 length``.
    A packed file (the open dataset's 1.0.1 files, ``VitalFile.to_vital``'s default, our
    writer) stores every device (type 9) and track info (type 0) before the first record
    (type 1), so they are known after a few hundred bytes instead of a full read
    (``VitalFile(path, header_only=True)`` decompresses and walks the whole file). A track
    info ends with the track's record bytes and its first and last record times. The
    infos are ``None`` for a file that is not packed; a stream that ends inside the infos
    gives those read so far, with ``cut`` set.

    Raises:
        ValueError: not a ``.vital`` file.
    """
    import gzip
    import struct

    with gzip.open(path, "rb") as f:
        try:
            if f.read(4) != b"VITA":
                raise ValueError("not a .vital file (no VITA signature)")
            f.read(4)
            (hlen,) = struct.unpack("<H", f.read(2))
            header = f.read(hlen)
            dtstart, dtend = struct.unpack_from("<dd", header, 10) if hlen >= 26 else (0.0, 0.0)
        except (EOFError, struct.error):
            return VitalHeader(0.0, 0.0, [], cut=True)
        if hlen < 27 or header[26] != 1:
            return VitalHeader(dtstart, dtend, None, cut=False)
        devices: dict[int, str] = {}
        infos: list[VitalTrackInfo] = []

        def string(buf: bytes, pos: int) -> tuple[str, int]:
            (n,) = struct.unpack_from("<I", buf, pos)
            return buf[pos + 4: pos + 4 + n].decode("utf-8", "ignore"), pos + 4 + n

        try:
            while True:
                head = f.read(5)
                if len(head) < 5:
                    break
                ptype, plen = struct.unpack("<BI", head)
                if ptype == 1:  # the first record: every track info has been seen
                    break
                buf = f.read(plen)
                if ptype == 9:
                    (did,) = struct.unpack_from("<I", buf, 0)
                    dtype, pos = string(buf, 4)
                    name, pos = string(buf, pos)
                    devices[did] = name or dtype
                elif ptype == 0:
                    fmt = buf[3]
                    tname, pos = string(buf, 4)  # u16 tid, u8 type, u8 fmt, then the name
                    _, pos = string(buf, pos)  # unit
                    pos += 4 + 4 + 4 + 4 + 8 + 8 + 1  # mindisp maxdisp col srate gain offset montype
                    did = struct.unpack_from("<I", buf, pos)[0] if len(buf) >= pos + 4 else 0
                    nbytes, t0, t1 = (struct.unpack_from("<Idd", buf, pos + 4)
                                      if len(buf) >= pos + 24 else (0, 0.0, 0.0))
                    rec_bytes = 17 + _FMT_BYTES.get(fmt, 4) if buf[2] == 2 else 0  # numeric only
                    infos.append(VitalTrackInfo(f"{devices[did]}/{tname}" if did in devices else tname,
                                            nbytes // rec_bytes if rec_bytes else 0, t0, t1))
        except (EOFError, struct.error, IndexError):  # the stream ends inside the infos
            return VitalHeader(dtstart, dtend, infos, cut=True)
        return VitalHeader(dtstart, dtend, infos, cut=False)


def packed_vital_track_names(path: Path) -> list[str] | None:
    """Track names from the first packets of a *packed* ``.vital`` file, or ``None``
    (see :func:`read_vital_header`)."""
    header = read_vital_header(path)
    if header.cut:
        raise EOFError("the file ends inside its track list")
    return None if header.infos is None else [i.name for i in header.infos]
