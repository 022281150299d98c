"""The only module that talks to VitalDB: the open-dataset API or a local copy of it.

Two sources share one interface (:class:`CaseSource`):

* :class:`VitalDBSource` reads the open dataset online through the ``vitaldb`` package and
  its documented API (``https://api.vitaldb.net``): the clinical table from ``/cases`` read
  with pandas (``vitaldb.load_clinical_data()`` with no case ids returns an empty frame in
  vitaldb 1.7.2), track presence from ``/trks`` (columns ``caseid, tname, tid``), and one
  case's tracks with ``vitaldb.VitalFile(caseid, track_names)``. Everything it downloads is
  kept in an on-disk cache, so each case is fetched once.
* :class:`LocalSource` reads a folder: a clinical table (``cases.csv`` with the API's
  columns, or PhysioNet's ``clinical_data.csv``, where ``age`` can be the string ``">89"``)
  and one file per case, ``<caseid>.vital`` / ``.csv`` / ``.parquet`` (PhysioNet's
  ``vital_files/0001.vital`` layout works too), each read with ``vitaldb.VitalFile(path)``.

Tracks are always requested by full ``Device/TRACK`` name and then picked by exact name,
because the package matches short names by suffix. Records are returned raw, at native
resolution, with times in seconds from ``casestart``: a ``.vital`` file's ``dtstart`` (VitalDB's
open dataset anonymises every file to start at ``casestart`` = 2100-01-01 00:00:00 UTC). A
``.csv`` or ``.parquet`` file has no start time of its own, so its earliest record is time 0.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import pandas as pd

from vdmadrl.data.vitalfile import (
    FILE_PROBLEMS,
    file_problem,
    packed_vital_track_names,
    read_vital_header,
)
from vdmadrl.io import atomic_path, damaged, load_npz, write_text

__all__ = [
    "CLINICAL_COLUMNS",
    "FILE_PROBLEMS",
    "PARTIAL_MARK",
    "CaseReadError",
    "CaseRecords",
    "CaseSource",
    "LocalSource",
    "VitalDBSource",
    "check_complete",
    "default_cache_dir",
    "file_problem",
    "normalize_clinical_table",
    "open_source",
    "read_case_file",
]

PARTIAL_MARK = ".synth-partial.json"
"""In a cohort folder while :func:`vdmadrl.physiology.synth.synthesize` writes
it (removed when the cohort is whole)."""


def check_complete(folder: str | os.PathLike[str]) -> None:
    """Refuse a cohort folder that :func:`vdmadrl.physiology.synth.synthesize` did not finish
    writing.

    Raises:
        ValueError: ``folder`` holds the mark of a cohort being written (or stopped while
            it was: killed, a full disk); the message says to rerun the command that wrote it.
    """
    mark = Path(folder) / PARTIAL_MARK
    if mark.exists():
        raise ValueError(f"{folder} holds a synthetic cohort that was not finished ({mark.name} "
                         "is there: its run was stopped or is still running); rerun the command "
                         "that wrote it (`vdmadrl data synth` or `vdmadrl reproduce`) to redo it")



log = logging.getLogger(__name__)

CLINICAL_COLUMNS: tuple[str, ...] = (
    "caseid", "casestart", "caseend", "anestart", "aneend", "opstart", "opend",
    "age", "sex", "height", "weight", "department", "ane_type",
)
"""Clinical-table columns the pipeline needs (the API serves 74; the rest pass through)."""

CASE_FILE_SUFFIXES: tuple[str, ...] = (".vital", ".parquet", ".csv")
CLINICAL_FILES: tuple[str, ...] = ("cases.csv", "clinical_data.csv")


class CaseReadError(RuntimeError):
    """A case's file could not be read (missing, truncated, corrupt or empty)."""


@dataclass
class CaseRecords:
    """One case's raw track records at native resolution.

    Attributes:
        caseid: the case id.
        tracks: full ``Device/TRACK`` name -> ``(t_s, values)``, two float64 arrays of equal
            length, ``t_s`` in seconds from casestart, in file order (not sorted, not
            de-duplicated: cleaning is :mod:`vdmadrl.data.preprocess`'s job).
        units: track name -> unit string as stored in the file.
        duration_s: ``dtend - dtstart`` of the file in seconds (0 if unknown).
        truncated: ``""`` for a complete file; for a truncated ``.vital`` file, a sentence
            saying so and how much of the recording the tracks read lost
            (:func:`read_case_file`).
    """

    caseid: int
    tracks: dict[str, tuple[np.ndarray, np.ndarray]]
    units: dict[str, str] = field(default_factory=dict)
    duration_s: float = 0.0
    truncated: str = ""

    def to_npz(self, path: Path) -> None:
        """Write the records to an ``.npz`` (plain arrays, no pickle)."""
        arrays: dict[str, np.ndarray] = {
            "caseid": np.array(self.caseid), "duration_s": np.array(self.duration_s),
            "names": np.array(list(self.tracks), dtype=str),
            "units": np.array([self.units.get(n, "") for n in self.tracks], dtype=str),
        }
        for i, (t, v) in enumerate(self.tracks.values()):
            arrays[f"t{i}"] = t
            arrays[f"v{i}"] = v
        with atomic_path(path) as tmp:
            np.savez_compressed(tmp, **arrays)

    @classmethod
    def from_npz(cls, path: Path) -> CaseRecords:
        """Read a cached case (:meth:`to_npz`); a damaged file is a ValueError naming it."""
        z = load_npz(path, what="cached VitalDB case",
                     required=("names", "units", "caseid", "duration_s"))
        try:
            names = [str(n) for n in z["names"]]
            units = [str(u) for u in z["units"]]
            tracks = {n: (z[f"t{i}"], z[f"v{i}"]) for i, n in enumerate(names)}
            return cls(int(z["caseid"]), tracks, dict(zip(names, units, strict=True)),
                       float(z["duration_s"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise damaged(path, "cached VitalDB case", exc) from None


def read_case_file(path: str | Path, tracks: Sequence[str], *, caseid: int | None = None,
                   interval_s: float | None = None) -> CaseRecords:
    """Read ``tracks`` (full names) from a local ``.vital`` / ``.csv`` / ``.parquet`` file.

    Tracks that the file does not have are simply absent from the result. A ``.vital`` file's
    whole gzip stream is checked first, because the vitaldb package stops silently where a
    truncated file ends: a truncated file is read as far as it goes and
    :attr:`CaseRecords.truncated` says how much of each track was lost (the caller decides
    whether to keep the case).

    Raises:
        CaseReadError: naming the case and the file, when it is missing, empty, not a
            ``.vital`` file, corrupt, or truncated before any record.
    """
    import vitaldb

    path = Path(path)
    cid = caseid if caseid is not None else _caseid_from_name(path)
    if not path.exists():
        raise CaseReadError(f"case {cid}: file {path} does not exist")
    kind, problem = file_problem(path)
    if kind and kind != "truncated":
        raise CaseReadError(f"case {cid}: {path.name}: {problem}")
    cut_early = f"case {cid}: {path.name} is truncated before its first record ({problem})"
    if path.suffix in (".csv", ".parquet"):
        _check_table_has_rows(path, cid)
    try:
        vf = vitaldb.VitalFile(str(path), list(tracks), interval=interval_s)
    except Exception as exc:  # the package raises many types on corrupt input
        if kind == "truncated":
            raise CaseReadError(cut_early) from exc
        raise CaseReadError(f"case {cid}: cannot read {path.name}: {type(exc).__name__}: {exc}") from exc
    if kind == "truncated" and not any(t.recs for t in (getattr(vf, "trks", None) or {}).values()):
        raise CaseReadError(cut_early)
    records = _records_from_vitalfile(vf, tracks, cid, origin=str(path.name))
    if kind == "truncated":
        records.truncated = _truncation_loss(path, problem, records, tracks,
                                             float(vf.dtstart or 0.0))
    return records


def _check_table_has_rows(path: Path, cid: int) -> None:
    """A ``.csv`` / ``.parquet`` case file must hold records (the vitaldb package divides by
    their count: a header alone gives ``ZeroDivisionError``)."""
    try:
        if path.suffix == ".csv":
            n = len(pd.read_csv(path, nrows=1))
        else:
            import pyarrow.parquet as pq

            n = pq.ParquetFile(path).metadata.num_rows
    except pd.errors.EmptyDataError:
        raise CaseReadError(f"case {cid}: {path.name}: empty file (no header, no records)") from None
    except Exception as exc:
        raise CaseReadError(f"case {cid}: cannot read {path.name}: {type(exc).__name__}: "
                            f"{str(exc).strip().splitlines()[0] if str(exc).strip() else ''}") from None
    if n == 0:
        raise CaseReadError(f"case {cid}: {path.name} holds a header and no records")


def _truncation_loss(path: Path, problem: str, records: CaseRecords, tracks: Sequence[str],
                     dtstart: float) -> str:
    """A sentence on what the tracks read lost to the truncation of ``path``.

    A packed file's track infos (at its start) give each track's last record time and its
    record bytes, so the loss is exact per track; for other files only the header's end time
    is known.
    """
    head = f"{path.name} is truncated ({problem})"
    header = read_vital_header(path)
    if header.infos is None:
        last = max((float(t.max()) for t, _ in records.tracks.values() if len(t)), default=0.0)
        return (f"{head}; the last record read is at {last:.0f} s, the header ends at "
                f"{header.dtend - dtstart:.0f} s")
    infos = header.infos
    lost: list[tuple[float, str]] = []
    for info in infos:
        if info.name not in tracks or info.n_records == 0:
            continue
        want_last = info.t_last - dtstart
        got = records.tracks.get(info.name)
        n_got = 0 if got is None else len(got[0])
        got_last = float(got[0].max()) if n_got else info.t_first - dtstart
        if n_got >= info.n_records and got_last >= want_last - 1e-6:
            continue
        span = want_last - got_last
        kept = f"{n_got / info.n_records:.0%} of its {info.n_records} records kept"
        lost.append((span, f"{info.name} ends at {got_last:.0f} s instead of {want_last:.0f} s "
                           f"({kept})" if n_got else f"{info.name}: every record lost"))
    if not lost:
        return f"{head}, after the tracks read: none of their records is lost"
    lost.sort(key=lambda x: -x[0])
    listed = "; ".join(text for _, text in lost[:3]) + (f"; and {len(lost) - 3} more" if len(lost) > 3 else "")
    return (f"{head}: {len(lost)} track(s) cut short, up to {lost[0][0] / 60:.1f} min of "
            f"recording lost: {listed}")


def _records_from_vitalfile(vf, tracks: Sequence[str], caseid: int, *, origin: str) -> CaseRecords:
    if not getattr(vf, "trks", None):
        raise CaseReadError(f"case {caseid}: {origin} holds no readable tracks (truncated or corrupt file?)")
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    units: dict[str, str] = {}
    dtstart = float(vf.dtstart or 0.0)
    for name in tracks:
        trk = vf.trks.get(name)  # exact name only: never the package's suffix match
        if trk is None or not trk.recs:
            continue
        recs = trk.recs
        if trk.type != 2:  # not numeric (waves, strings): not a signal of this project
            continue
        t = np.fromiter((r["dt"] for r in recs), dtype=np.float64, count=len(recs)) - dtstart
        v = np.fromiter((r["val"] for r in recs), dtype=np.float64, count=len(recs))
        out[name] = (t, v)
        units[name] = str(trk.unit)
    duration = float(vf.dtend - vf.dtstart) if vf.dtend and vf.dtstart else 0.0
    return CaseRecords(caseid, out, units, duration)


_NUMBER = re.compile(r"(\d+)$")


def _caseid_from_name(path: Path) -> int:
    m = _NUMBER.search(path.stem)
    if not m:
        raise ValueError(f"cannot derive a case id from file name {path.name!r}")
    return int(m.group(1))


def normalize_clinical_table(df: pd.DataFrame, *, source: str = "clinical table") -> pd.DataFrame:
    """Bring a clinical table to the API's layout and types.

    Accepts the API's ``/cases`` table and PhysioNet's ``clinical_data.csv`` (same column
    names; ``age`` may be the top-coded string ``">89"``, which becomes 90 with
    ``age_topcoded = True``). Numeric columns are coerced; ``caseid`` must be present and
    unique.
    """
    df = df.copy()
    df.columns = [str(c).strip() for c in df.columns]
    if "caseid" not in df.columns:
        raise ValueError(f"{source}: no 'caseid' column (found {list(df.columns)[:10]}...)")
    df["caseid"] = pd.to_numeric(df["caseid"], errors="coerce")
    if df["caseid"].isna().any():
        raise ValueError(f"{source}: non-numeric caseid values")
    df["caseid"] = df["caseid"].astype(np.int64)
    if df["caseid"].duplicated().any():
        dup = df.loc[df["caseid"].duplicated(), "caseid"].head(5).tolist()
        raise ValueError(f"{source}: duplicate caseids {dup}")
    if "age" in df.columns:
        raw = df["age"].astype("string").str.strip()
        topcoded = raw.str.startswith(">").fillna(False).astype(bool)
        df["age"] = pd.to_numeric(raw.str.lstrip(">"), errors="coerce")
        df.loc[topcoded, "age"] = df.loc[topcoded, "age"] + 1.0
        df["age_topcoded"] = topcoded
    for col in ("casestart", "caseend", "anestart", "aneend", "opstart", "opend",
                "height", "weight", "bmi", "asa"):
        if col in df.columns:
            df[col] = pd.to_numeric(df[col], errors="coerce")
    for col in ("sex", "department", "ane_type"):
        if col in df.columns:
            df[col] = df[col].astype("string").str.strip()
    return df.sort_values("caseid").reset_index(drop=True)


class CaseSource(Protocol):
    """What the pipeline needs from a data source."""

    name: str

    def clinical_table(self) -> pd.DataFrame: ...

    def track_presence(self, caseids: Iterable[int] | None = None, *, n_jobs: int = 1) -> pd.DataFrame:
        """A long table ``caseid, tname`` of the tracks each case has."""
        ...

    def load_case(self, caseid: int, tracks: Sequence[str]) -> CaseRecords: ...


class LocalSource:
    """A folder with a clinical table and one file per case.

    Args:
        root: the folder. The clinical table is ``root/cases.csv`` or
            ``root/clinical_data.csv`` unless ``clinical`` is given. Case files are found in
            ``root`` and ``root/vital_files`` by name: ``<caseid>.vital`` (or ``0001.vital``),
            ``.parquet`` or ``.csv``.
        clinical: an explicit path to the clinical table.
    """

    def __init__(self, root: str | Path, *, clinical: str | Path | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"source folder {self.root} does not exist")
        check_complete(self.root)  # never half a synthetic cohort
        self.name = str(self.root)
        self._clinical_path = Path(clinical) if clinical else self._find_clinical()
        self._files: dict[int, Path] | None = None
        self.header_errors: dict[int, str] = {}
        """caseid -> message, for case files whose track list could not be read."""

    def _find_clinical(self) -> Path:
        for name in CLINICAL_FILES:
            if (self.root / name).exists():
                return self.root / name
        raise FileNotFoundError(
            f"{self.root}: no clinical table ({' or '.join(CLINICAL_FILES)}); "
            "write one with the VitalDB /cases columns")

    def clinical_table(self) -> pd.DataFrame:
        """The clinical table, normalized.

        Raises:
            ValueError: the file is empty or not a CSV table (the message names it).
        """
        path = self._clinical_path
        try:
            table = pd.read_csv(path, low_memory=False)
        except pd.errors.EmptyDataError:
            raise ValueError(f"clinical table {path} is empty (0 bytes or no header); write "
                             "one with the VitalDB /cases columns") from None
        except (UnicodeDecodeError, pd.errors.ParserError) as exc:
            raise ValueError(f"clinical table {path} is not a CSV table or is damaged "
                             f"({type(exc).__name__})") from None
        return normalize_clinical_table(table, source=str(path))

    def case_files(self) -> dict[int, Path]:
        """caseid -> file, preferring ``.vital`` over ``.parquet`` over ``.csv``."""
        if self._files is None:
            files: dict[int, Path] = {}
            for folder in (self.root, self.root / "vital_files"):
                if not folder.is_dir():
                    continue
                for p in sorted(folder.iterdir()):
                    if p.suffix not in CASE_FILE_SUFFIXES or p.name in CLINICAL_FILES:
                        continue
                    if not _NUMBER.search(p.stem) or not p.stem.isdigit():
                        continue
                    cid = int(p.stem)
                    old = files.get(cid)
                    if old is None or (CASE_FILE_SUFFIXES.index(p.suffix)
                                       < CASE_FILE_SUFFIXES.index(old.suffix)):
                        files[cid] = p
            self._files = files
        return self._files

    def track_presence(self, caseids: Iterable[int] | None = None, *, n_jobs: int = 1) -> pd.DataFrame:
        """Scan the case files' headers for their track names (``n_jobs`` processes).

        A ``trks.csv`` (``caseid, tname``) in the folder is used instead when present. A file
        whose header cannot be read contributes no rows and is listed in
        :attr:`header_errors` (the case is reported as unreadable).
        """
        wanted = None if caseids is None else {int(c) for c in caseids}
        trks = self.root / "trks.csv"
        if trks.exists():
            df = pd.read_csv(trks)
            df = df[["caseid", "tname"]]
            return df if wanted is None else df[df["caseid"].isin(wanted)]
        files = [(cid, p) for cid, p in self.case_files().items() if wanted is None or cid in wanted]
        if n_jobs > 1 and len(files) > 1:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=min(n_jobs, len(files))) as pool:
                scanned = list(pool.map(_scan_track_names, files,
                                        chunksize=max(1, len(files) // (8 * n_jobs))))
        else:
            scanned = [_scan_track_names(f) for f in files]
        rows: list[tuple[int, str]] = []
        for (cid, _), (names, error) in zip(files, scanned, strict=True):
            if error:
                log.warning("%s", error)
                self.header_errors[cid] = error
            rows.extend((cid, str(n)) for n in names)
        return pd.DataFrame(rows, columns=["caseid", "tname"])

    def load_case(self, caseid: int, tracks: Sequence[str]) -> CaseRecords:
        path = self.case_files().get(int(caseid))
        if path is None:
            raise CaseReadError(f"case {caseid}: no case file in {self.root}")
        return read_case_file(path, tracks, caseid=int(caseid))


def _scan_track_names(item: tuple[int, Path]) -> tuple[list[str], str]:
    """``(caseid, path) -> (track names, error message or "")`` from a case file's header."""
    import vitaldb

    cid, path = item
    try:
        if path.suffix == ".vital":
            names = packed_vital_track_names(path)
            if names is None:  # not packed: track infos may follow records; read it all
                names = list(vitaldb.VitalFile(str(path), header_only=True).get_track_names())
            return names, ""
        if path.suffix == ".parquet":
            return _parquet_track_names(path), ""
        return [c for c in pd.read_csv(path, nrows=0).columns if c != "Time"], ""
    except Exception as exc:
        kind, problem = file_problem(path)
        if kind == "truncated":
            return [], f"case {cid}: {path.name} is truncated before its first record ({problem})"
        if kind:
            return [], f"case {cid}: {path.name}: {problem}"
        return [], f"case {cid}: cannot read {path.name}: {type(exc).__name__}: {exc}"


def _parquet_track_names(path: Path) -> list[str]:
    import pyarrow.parquet as pq

    schema = pq.read_schema(path)
    cols = schema.names
    if "tname" in cols:  # vitaldb >= 1.7 long format
        return sorted(set(pq.read_table(path, columns=["tname"]).column("tname").to_pylist()))
    return [c for c in cols if "/" in c]


def default_cache_dir() -> Path:
    """``$VDMADRL_CACHE`` or ``$XDG_CACHE_HOME/vdmadrl`` (``~/.cache/vdmadrl``)."""
    env = os.environ.get("VDMADRL_CACHE")
    if env:
        return Path(env)
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "vdmadrl"


class VitalDBSource:
    """The VitalDB open dataset, online, with an on-disk cache.

    The API root is ``vitaldb.dataset.api_url`` (``https://api.vitaldb.net``), so the
    package and this class always agree on where the data lives; tests point both at a
    local stand-in server.

    Args:
        cache_dir: where downloaded tables and cases are kept
            (default :func:`default_cache_dir` ``/vitaldb``).
    """

    name = "vitaldb"

    def __init__(self, cache_dir: str | Path | None = None) -> None:
        self.cache_dir = Path(cache_dir) if cache_dir else default_cache_dir() / "vitaldb"
        (self.cache_dir / "cases").mkdir(parents=True, exist_ok=True)

    @staticmethod
    def api_url() -> str:
        import vitaldb.dataset

        return str(vitaldb.dataset.api_url).rstrip("/")

    def _table(self, endpoint: str) -> pd.DataFrame:
        cached = self.cache_dir / f"{endpoint}.csv.gz"
        if cached.exists():
            return pd.read_csv(cached, low_memory=False)
        url = f"{self.api_url()}/{endpoint}"
        log.info("downloading %s", url)
        df = pd.read_csv(url, low_memory=False)
        with atomic_path(cached) as tmp:
            df.to_csv(tmp, index=False, compression="gzip")
        return df

    def clinical_table(self) -> pd.DataFrame:
        return normalize_clinical_table(self._table("cases"), source="VitalDB /cases")

    def track_presence(self, caseids: Iterable[int] | None = None, *, n_jobs: int = 1) -> pd.DataFrame:
        df = self._table("trks")
        missing = {"caseid", "tname"} - set(df.columns)
        if missing:
            raise ValueError(f"VitalDB /trks: missing columns {sorted(missing)}")
        df = df[["caseid", "tname"]]
        if caseids is not None:
            df = df[df["caseid"].isin({int(c) for c in caseids})]
        return df

    def load_case(self, caseid: int, tracks: Sequence[str]) -> CaseRecords:
        """Download (once) and return the case's ``tracks`` through ``vitaldb.VitalFile``.

        The cache key is the case id; a cached case that lacks a requested track that was
        never asked for is downloaded again with the union of the track lists.
        """
        import vitaldb

        caseid = int(caseid)
        path = self.cache_dir / "cases" / f"{caseid}.npz"
        asked_path = path.with_suffix(".tracks")
        asked = set(asked_path.read_text().split("\n")) - {""} if asked_path.exists() else set()
        if path.exists() and set(tracks) <= asked:
            try:
                rec = CaseRecords.from_npz(path)
            except ValueError as exc:  # a damaged cache entry is downloaded again
                log.warning("%s; downloading case %d again", exc, caseid)
            else:
                rec.tracks = {k: v for k, v in rec.tracks.items() if k in tracks}
                return rec
        want = sorted(asked | set(tracks))
        log.info("case %d: downloading %d tracks", caseid, len(want))
        try:
            vf = vitaldb.VitalFile(caseid, want)
        except Exception as exc:
            raise CaseReadError(f"case {caseid}: download failed: {type(exc).__name__}: {exc}") from exc
        rec = _records_from_vitalfile(vf, want, caseid, origin=f"VitalDB case {caseid}")
        rec.to_npz(path)
        write_text(asked_path, "\n".join(want))
        rec.tracks = {k: v for k, v in rec.tracks.items() if k in tracks}
        return rec


def open_source(source: str | Path, *, cache_dir: str | Path | None = None) -> CaseSource:
    """``"vitaldb"`` -> :class:`VitalDBSource`; a folder -> :class:`LocalSource`."""
    if str(source) == "vitaldb":
        return VitalDBSource(cache_dir)
    return LocalSource(source)
