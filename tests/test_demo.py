"""``bevgs demo``: the whole pipeline on a small synthetic set, and its report's table of the
model alone (mono) and on the road plane the stereo and temporal sweeps measure."""

from __future__ import annotations

import json
import math
import re

import pytest

from bevgs.commands.demo import SOURCE_ROWS, run_demo, sources_report_lines

HEADER = "| | AAE (cm) | plane-free AAE (cm) | relief gain | relief corr | frames that fell back |"
KEYS = ("aae_cm", "plane_free_aae_cm", "relief_gain", "relief_corr")


def _table(text: str) -> dict[str, list[str]]:
    """Row name -> cells of the report's mono / stereo / temporal table."""
    lines = text.splitlines()
    assert HEADER in lines, "the report has no mono / stereo / temporal table"
    rows = {}
    for line in lines[lines.index(HEADER) + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[re.sub(r"^\[(.*)\]\(.*\)$", r"\1", cells[0])] = cells[1:]
    return rows


def _metrics(aae, fallback=None, gain=0.5):
    m = {"aae_cm": aae, "plane_free_aae_cm": 0.3, "relief_gain": gain, "relief_corr": 0.9, "n_samples": 4,
         "relief_threshold_cm": 1.0}
    if fallback is not None:
        m["sweep"] = {"n_frames_fallback": fallback}
    return m


def test_sources_table_rows(tmp_path):
    lines = sources_report_lines(tmp_path, _metrics(1.2), {"right": _metrics(0.6, 0), "prev": _metrics(1.0, 1, None),
                                                           "right_relief": _metrics(0.4, 0)})
    rows = _table("\n".join(lines))
    assert list(rows) == ["mono", "stereo (right)", "stereo + relief (right, relief head)", "temporal (prev)"]
    assert rows["stereo + relief (right, relief head)"][0] == "0.400"
    assert rows["mono"] == ["1.200", "0.300", "0.500", "0.900", "n/a"]
    assert rows["stereo (right)"][-1] == "0 of 4" and rows["temporal (prev)"][-1] == "1 of 4"
    assert rows["temporal (prev)"][2] == "n/a"  # no qualifying cell: no gain, said so
    assert "(eval_sources/right/metrics.json)" in "\n".join(lines)
    assert sources_report_lines(tmp_path, _metrics(1.2), None) == []  # no model run: no table


@pytest.mark.slow
def test_demo_report_compares_mono_stereo_temporal(tmp_path):
    out = tmp_path / "demo"
    report = run_demo(out, sequences=1, frames=4, video_frames=2)  # one test chunk of 2 frames
    rows = _table(report.read_text())
    assert list(rows) == ["mono"] + [row[0] for row in SOURCE_ROWS]
    for name, cells in rows.items():
        values = [float(c) for c in cells[:4]]
        assert all(math.isfinite(v) for v in values), (name, cells)
    mono = json.loads((out / "eval" / "metrics.json").read_text())
    assert [float(c) for c in rows["mono"][:4]] == pytest.approx([mono[k] for k in KEYS], abs=5e-4)
    for name, folder, _, readout, later in SOURCE_ROWS:
        m = json.loads((out / "eval_sources" / folder / "metrics.json").read_text())
        assert (m["sweep"].get("readout") or "direct") == readout, m["sweep"]
        assert m["n_samples"] == mono["n_samples"] == 2
        assert [float(c) for c in rows[name][:4]] == pytest.approx([m[k] for k in KEYS], abs=5e-4)
        assert rows[name][4] == f"{m['sweep']['n_frames_fallback']} of 2"
        assert ("later_frames" in m) == bool(later)
    assert rows["temporal (prev)"][4] == "1 of 2"  # the chunk's first frame has no previous frame
    assert not (out / "eval_sources" / "right" / "examples").exists()  # geometry only, no figures
