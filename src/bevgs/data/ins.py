"""INS/GNSS records: the one reader of every file that holds them.

An RSRD index pickle (``rsrd.load_index``) and a user's drive (``bevgs map --images --ins``:
JSON, CSV or an index pickle) are read by ``read_ins_file``. Every record, whatever the
format, goes through ``validate.ins_record`` (finite values within ``validate.LIMITS``); a
refusal names the file, the record (or the CSV row and line) and the field.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from .. import validate as V
from ..fileio import safe_pickle_load
from . import safe_paths as SP

#: The INS keys of a user's drive (JSON or CSV): what placing a frame needs.
INS_KEYS = ("time", "lon", "lat", "alt", "yaw", "pitch", "roll")


def read_ins_file(path, error=V.InputError, dataset_index: bool = False) -> list[dict]:
    """The INS records of one file, each checked by ``validate.ins_record``.

    A user's file (``dataset_index`` False) is JSON (a list of records), CSV (a header row)
    or an RSRD index pickle, by its suffix. Keys: time (the image's file name without
    extension), lon, lat (deg), alt (mm, as RSRD; or alt_m in metres), yaw, pitch, roll (deg,
    RSRD convention); a time given twice is refused.

    ``dataset_index``: the file is an index pickle of a dataset, read whatever its name, as
    ``rsrd.load_index`` reads it (a missing file is the pickle reader's error; times may
    repeat across a dataset's chunks, which are read one at a time)."""
    path = Path(path)
    if dataset_index:
        return _index_records(path, error)
    if not path.is_file():
        raise error(f"{path}: INS file not found")
    suffix = path.suffix.lower()
    if suffix == ".pkl":
        records = _index_records(path, error)
    elif suffix in (".json", ".csv"):
        records = _table_records(path, suffix, error)
    else:
        raise error(f"{path}: INS file must be .json, .csv or an RSRD index .pkl")
    return _unique_times(records, path, error)


def record_origin(record: dict) -> tuple[float, float, float]:
    """(lon, lat, alt in m) of an INS record (its altitude is in mm): a map's origin when it
    is the drive's first frame."""
    return float(record["lon"]), float(record["lat"]), float(record["alt"]) / 1000.0


def _index_records(path: Path, error) -> list[dict]:
    """An index pickle's records: every ``validate.RECORD_FIELDS`` field checked, the time and path
    checked as the file and folder names they become (``safe_paths``)."""
    records = safe_pickle_load(path)
    if not isinstance(records, (list, tuple)):
        raise error(f"{path}: index must be a list of frame records, got {V.describe(records)}")
    out = []
    for i, rec in enumerate(records):
        if not isinstance(rec, dict):
            raise error(f"{path}: record {i} is a {V.describe(rec)}, expected a dict")
        rec = V.ins_record(rec, f"{path}: record {i}", error=error)
        SP.rsrd_time(rec["time"], f"{path}: record {i}", error=error)
        SP.rsrd_sequence(rec["path"], f"{path}: record {i}", error=error)
        out.append(rec)
    return out


def _table_records(path: Path, suffix: str, error) -> list[dict]:
    """The records of a JSON or CSV file, their numbers parsed and checked."""
    try:
        if suffix == ".json":  # utf-8-sig: a byte-order mark (as some editors write) is not part of the text
            records = json.loads(path.read_text(encoding="utf-8-sig"))
            where = "record {i}"
        else:
            with path.open(newline="", encoding="utf-8-sig") as f:
                records = list(csv.DictReader(f))
            where = "row {i} (line {line})"
    except (ValueError, RecursionError, csv.Error, UnicodeDecodeError) as e:  # JSONDecodeError is a ValueError
        raise error(f"{path}: unreadable INS file ({str(e)[:200]})") from None
    except OSError as e:
        raise error(f"{path}: cannot read the INS file ({e.strerror or e})") from None
    if not isinstance(records, list):
        raise error(f"{path}: expected a list of INS records, got {V.describe(records)}")
    return [_table_record(r, f"{path}: " + where.format(i=i + 1 if suffix == ".csv" else i, line=i + 2), error)
            for i, r in enumerate(records)]


def _table_record(r, source: str, error) -> dict:
    """One JSON or CSV record as an INS record: alt_m taken as mm, numbers parsed, the time a
    string, then ``validate.ins_record``."""
    if not isinstance(r, dict):
        raise error(f"{source} is {V.describe(r)}, expected a mapping of {', '.join(INS_KEYS)}")
    r = {k: v for k, v in r.items() if isinstance(k, str)}  # a CSV row's extra cells have the key None
    if "alt" not in r and r.get("alt_m") not in (None, ""):
        r["alt"] = _ins_number(r["alt_m"], "alt_m", source, error) * 1000.0
    missing = [k for k in INS_KEYS if r.get(k) in (None, "")]
    if missing:
        raise error(f"{source} is missing {missing} (keys: time, lon, lat, alt in mm or alt_m, yaw, pitch, "
                    "roll in degrees)")
    rec = {k: _ins_number(r[k], k, source, error) for k in INS_KEYS if k != "time"}
    t = r["time"]
    rec["time"] = t.strip() if isinstance(t, str) else (repr(t) if isinstance(t, (int, float)) and
                                                         not isinstance(t, bool) else t)
    return V.ins_record(rec, source, keys=INS_KEYS, error=error)


def _ins_number(value, key: str, source: str, error) -> float:
    """A CSV cell or JSON value of an INS record as a float (``validate.ins_record`` then
    checks it is finite and plausible)."""
    if isinstance(value, str):
        try:
            return float(value.strip())
        except ValueError:
            raise error(str(V.fail(source, key, value, "a number"))) from None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise error(str(V.fail(source, key, value, "a number")))
    return float(value)


def _unique_times(records: list[dict], path: Path, error) -> list[dict]:
    """``records``, refused where two have the same time (a frame has one record)."""
    seen = {}
    for i, r in enumerate(records):
        if r["time"] in seen:
            raise error(f"{path}: records {seen[r['time']]} and {i} have the same time {r['time']!r}; "
                        "each frame needs one record")
        seen[r["time"]] = i
    return records
