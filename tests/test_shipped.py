"""The shipped model: its config and weights load and reproduce its recorded metrics."""

import pytest

from bevgs.eval.reference import reference_metrics
from bevgs.model import shipped_model_path
from bevgs.model.model_file import read_model_meta


def test_shipped_model_file_is_small_and_complete():
    path = shipped_model_path()
    assert path.is_file(), f"{path} is missing from the package"
    assert path.stat().st_size <= 25e6
    meta = read_model_meta(path)
    assert meta["config"]["preset"] == "cpu"
    assert {"aae_cm", "psnr_right", "set"} <= set(meta["reference"])
    assert meta.get("commands"), "the commands that trained the model are recorded"


@pytest.mark.slow
def test_shipped_model_reproduces_its_recorded_metrics(tmp_path, shipped):
    loaded = shipped
    assert loaded.config.preset == "cpu" and loaded.source == "shipped"
    got = reference_metrics(loaded.model, loaded.config, tmp_path / "reference")
    want = loaded.info["reference"]
    assert got["n_samples"] == want["n_samples"]
    assert got["aae_cm"] == pytest.approx(want["aae_cm"], abs=0.02)
    assert got["psnr_right"] == pytest.approx(want["psnr_right"], abs=0.1)
