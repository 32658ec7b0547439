"""Fuzzing the readers of outside data: pickle, PCD, calibration, camera file, INS record,
model file. Arbitrary bytes and structured mutations of valid files.

The property, for every input: the reader returns a correct result (finite, of the
right shape, within the physical ranges) or raises a bevgs ``InputError`` (or
FileNotFoundError) with a short message; never any other exception, and never more
than ``MEMORY_BUDGET`` of allocations (traced by tracemalloc, NumPy's included).

Profiles: ``ci`` (the default: derandomized, a fixed number of examples, the whole
module well under a minute on 2 cores) and ``dev`` (more, random examples); choose
with ``BEVGS_FUZZ_PROFILE=dev``.
"""

from __future__ import annotations

import json
import os
import pickle
import tempfile
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from bevgs import validate as V  # noqa: E402
from bevgs.config import get_preset  # noqa: E402
from bevgs.data.pcd import read_pcd, write_pcd  # noqa: E402
from bevgs.data.rsrd import load_calibration, load_gt, load_index  # noqa: E402
from bevgs.fileio import safe_pickle_load  # noqa: E402
from bevgs.infer.camera_file import load_camera_file, load_ins_record  # noqa: E402
from bevgs.model.model_file import export_model, read_model_file  # noqa: E402

settings.register_profile("ci", derandomize=True, max_examples=60, deadline=None, database=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("dev", max_examples=1000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.load_profile(os.environ.get("BEVGS_FUZZ_PROFILE", "ci"))

MEMORY_BUDGET = 64 << 20  # bytes; the valid inputs here need well under 1 MiB
WORK = Path(tempfile.mkdtemp(prefix="bevgs_fuzz_"))


def holds(read, *args):
    """Run a reader under the property; returns its result, or None for a clear refusal."""
    tracemalloc.start()
    try:
        try:
            result = read(*args)
        except (V.InputError, FileNotFoundError) as e:
            assert 0 < len(str(e)) < 2000, "a refusal is a short message"
            result = None
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < MEMORY_BUDGET, f"{peak / 2 ** 20:.0f} MiB allocated"
    return result


def write(name: str, data: bytes) -> Path:
    p = WORK / name
    p.write_bytes(data)
    return p


# ------------------------------------------------------------------ mutations of valid files


@st.composite
def mutated(draw, valid: bytes):
    """``valid`` with a few bytes flipped, inserted, deleted, or cut short."""
    data = bytearray(valid)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "insert", "delete", "truncate", "byte"]))
        i = draw(st.integers(0, max(len(data) - 1, 0)))
        if kind == "flip" and data:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "byte" and data:
            data[i] = draw(st.integers(0, 255))
        elif kind == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif kind == "delete":
            del data[i:i + draw(st.integers(1, 16))]
        else:
            del data[i:]
    return bytes(data)


def _valid_record(i=0):
    return {"time": f"20230317065805.{i:03d}", "lon": 121.19, "lat": 31.07, "alt": 7306.2, "vel_e": 3243.6,
            "vel_n": -8685.6, "yaw": 202.9, "roll": 0.92, "pitch": -1.46, "path": "dense/2023-03-17-seq0000"}


def _valid_calib():
    R = np.array([[0.99997107, 0.00674081, 0.00352317], [0.00550804, -0.32233659, -0.9466091],
                  [-0.00524526, 0.94660112, -0.3223644]])
    return {"K": np.array([[997.7, 0, 498.2], [0, 997.7, 259.4], [0, 0, 1.0]]), "B": 118.9, "R": R,
            "T": np.array([0.049, -0.279, -0.121]), "Width": 960, "Height": 540}


def _valid_gt():
    rng = np.random.default_rng(0)
    return [rng.normal(size=(164, 64)).astype(np.float32), rng.random((164, 64)) > 0.3]


VALID_PICKLES = [pickle.dumps(obj, protocol=p) for p in (2, 4, 5)
                 for obj in ([_valid_record(0), _valid_record(1)], _valid_calib(), _valid_gt())]

# hostile values of any kind, for structured mutations
NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10 ** 40, 10 ** 40),
                    st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, 90.0, 70.0, -31.0, 61.0]))
VALUES = st.recursive(
    st.one_of(NUMBERS, st.booleans(), st.none(), st.text(max_size=20), st.binary(max_size=20)),
    lambda inner: st.one_of(st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=5), inner, max_size=4)),
    max_leaves=20)


# ------------------------------------------------------------------ pickle


@pytest.mark.slow
@given(st.binary(max_size=4000))
def test_fuzz_pickle_arbitrary_bytes(data):
    holds(safe_pickle_load, write("any.pkl", data))


@given(st.sampled_from(VALID_PICKLES).flatmap(mutated))
def test_fuzz_pickle_mutations_of_valid_files(data):
    p = write("mut.pkl", data)
    holds(safe_pickle_load, p)
    for reader in (load_index, load_calibration, load_gt):
        out = holds(reader, p)
        if reader is load_gt and out is not None:
            gt, mask = out
            assert gt.shape == mask.shape == (164, 64) and np.isfinite(gt[mask]).all()


# ------------------------------------------------------------------ INS record (index pickles, --ins)


@given(st.lists(st.tuples(st.sampled_from(sorted(V.RECORD_FIELDS) + ["extra"]), VALUES), max_size=3),
       st.integers(1, 3))
@pytest.mark.slow
def test_fuzz_ins_records(edits, n):
    records = [_valid_record(i) for i in range(n)]
    for key, value in edits:
        records[0][key] = value
    p = write("index.pkl", pickle.dumps(records))
    out = holds(load_index, p)
    if out is not None:
        assert len(out) == n
        for rec in out:
            for key, (typ, limit) in V.RECORD_FIELDS.items():
                assert isinstance(rec[key], typ)
                if limit:
                    assert V.LIMITS[limit].contains(rec[key])
    q = write("ins.json", json.dumps(records[0], default=str).encode())
    out = holds(load_ins_record, q)
    if out is not None:
        assert all(np.isfinite(out[k]) for k in V.ATTITUDE_KEYS)


@given(st.binary(max_size=300))
def test_fuzz_ins_record_file_bytes(data):
    holds(load_ins_record, write("ins_any.json", data))


# ------------------------------------------------------------------ calibration


@given(st.lists(st.tuples(st.sampled_from(["K", "B", "R", "T", "Width", "Height"]),
                          st.one_of(VALUES, st.builds(lambda a: np.asarray(a), st.lists(NUMBERS, max_size=12)))),
                min_size=1, max_size=3))
def test_fuzz_calibration_values(edits):
    d = _valid_calib()
    for key, value in edits:
        d[key] = value
    cal = holds(load_calibration, write("calib.pkl", pickle.dumps(d)))
    if cal is not None:
        assert np.isfinite(cal.K).all() and V.LIMITS["focal_px"].contains(cal.K[0, 0])
        assert abs(np.linalg.det(cal.R) - 1) < 1e-3 and V.LIMITS["baseline_m"].contains(cal.baseline_m)
        assert np.isfinite(cal.T).all() and isinstance(cal.width, int)


# ------------------------------------------------------------------ camera file


CAMERA = {"width": 960, "height": 540, "K": [[1004.8, 0.0, 498.2], [0.0, 1004.8, 259.5], [0.0, 0.0, 1.0]],
          "camera_height": 1.1, "pitch_deg": 19.0, "roll_deg": 0.0, "baseline": 0.1188}


@given(st.lists(st.tuples(st.sampled_from(sorted(CAMERA) + ["fx", "fy", "cx", "cy"]), VALUES), min_size=1,
                max_size=3), st.sampled_from(["yaml", "json"]))
@pytest.mark.slow
def test_fuzz_camera_file_values(edits, fmt):
    d = dict(CAMERA)
    for key, value in edits:
        d[key] = value
    if fmt == "json":
        text = json.dumps(d, default=repr)
    else:
        text = yaml.safe_dump({k: (v.decode("latin-1") if isinstance(v, bytes) else v) for k, v in d.items()})
    spec = holds(load_camera_file, write(f"cam.{fmt}", text.encode()))
    if spec is not None:
        assert np.isfinite(spec.K).all() and spec.width >= 16 and spec.height >= 16
        assert V.LIMITS["camera_height_m"].contains(spec.camera_height)
        assert np.isfinite([spec.pitch, spec.roll]).all()


@given(st.sampled_from([yaml.safe_dump(CAMERA).encode(), json.dumps(CAMERA).encode()]).flatmap(mutated))
def test_fuzz_camera_file_mutations(data):
    for name in ("cam_m.yaml", "cam_m.json"):
        holds(load_camera_file, write(name, data))


# ------------------------------------------------------------------ point clouds


def _valid_pcd(binary: bool) -> bytes:
    p = WORK / "valid.pcd"
    write_pcd(p, np.random.default_rng(0).normal(size=(30, 3)), binary=binary)
    return p.read_bytes()


VALID_PCDS = [_valid_pcd(True), _valid_pcd(False)]
HEADER_LINES = {
    "FIELDS": st.lists(st.sampled_from(["x", "y", "z", "intensity", "rgb"]), max_size=5).map(" ".join),
    "SIZE": st.lists(st.sampled_from(["1", "2", "4", "8", "3", "-4", "x"]), max_size=5).map(" ".join),
    "TYPE": st.lists(st.sampled_from(["F", "I", "U", "Q"]), max_size=5).map(" ".join),
    "COUNT": st.lists(st.sampled_from(["1", "0", "3", "-1", "70000"]), max_size=5).map(" ".join),
    "WIDTH": st.sampled_from(["30", "0", "-1", "10", "99999999999", "abc"]),
    "HEIGHT": st.sampled_from(["1", "0", "2", "-3"]),
    "POINTS": st.sampled_from(["30", "29", "31", "0", "-5", "10000000000", "7x"]),
    "DATA": st.sampled_from(["binary", "ascii", "binary_compressed", ""]),
}


@given(st.sampled_from(VALID_PCDS).flatmap(mutated))
def test_fuzz_pcd_mutations_of_valid_files(data):
    pts = holds(read_pcd, write("mut.pcd", data))
    if pts is not None:
        assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) > 0 and np.isfinite(pts).all()


@given(st.fixed_dictionaries({}, optional=HEADER_LINES), st.binary(max_size=800), st.booleans())
def test_fuzz_pcd_headers(lines, body, ascii_body):
    base = {"FIELDS": "x y z", "SIZE": "4 4 4", "TYPE": "F F F", "COUNT": "1 1 1", "WIDTH": "30", "HEIGHT": "1",
            "POINTS": "30", "DATA": "binary"}
    base.update(lines)
    header = "VERSION 0.7\n" + "".join(f"{k} {v}\n" for k, v in base.items())
    if ascii_body:
        body = "".join(f"{a} {b} {c}\n" for a, b, c in np.random.default_rng(len(body)).normal(size=(30, 3))).encode()
    pts = holds(read_pcd, write("head.pcd", header.encode() + body))
    if pts is not None:
        assert pts.shape[1] == 3 and len(pts) > 0 and np.isfinite(pts).all()


@given(st.binary(max_size=2000))
def test_fuzz_pcd_arbitrary_bytes(data):
    holds(read_pcd, write("any.pcd", data))


# ------------------------------------------------------------------ model file


def _valid_model() -> tuple[bytes, bytes]:
    torch.manual_seed(0)
    path = export_model(torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.Linear(3, 2)), get_preset("cpu"),
                        WORK / "valid.safetensors", {"name": "fuzz"})
    return path.read_bytes(), path.with_suffix(".json").read_bytes()


WEIGHTS, META = _valid_model()


@given(st.one_of(mutated(WEIGHTS), st.binary(max_size=600)))
def test_fuzz_model_file_weights(weights):
    p = write("m.safetensors", weights)
    write("m.json", META)
    out = holds(read_model_file, p)
    if out is not None:
        state, cfg, meta = out
        assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())


@given(st.one_of(mutated(META), st.binary(max_size=300)))
def test_fuzz_model_file_metadata(meta):
    p = write("m2.safetensors", WEIGHTS)
    write("m2.json", meta)
    holds(read_model_file, p)
