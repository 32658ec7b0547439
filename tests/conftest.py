"""Shared fixtures: a tiny synthetic dataset in RSRD layout, generated once per test run."""

import os

# Spinning OpenMP threads slow torch and numba several-fold on a busy machine; set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "passive")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(2)


@pytest.fixture(autouse=True)
def _torch_threads_as_they_were():
    """A command run in-process with ``--threads N`` sets torch's thread count for the whole
    process; put it back, so that no test's numbers depend on the tests before it."""
    n = torch.get_num_threads()
    yield
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


@pytest.fixture(scope="session")
def shipped():
    """The shipped model, loaded once per test run (``bevgs.model.load_model()``). Shared:
    a test must not change its weights, and the run fails at the end if one did."""
    from bevgs.model import load_model

    loaded = load_model()
    before = {k: v.clone() for k, v in loaded.model.state_dict().items()}
    yield loaded
    changed = [k for k, v in loaded.model.state_dict().items() if not torch.equal(v, before[k])]
    assert not changed, f"a test changed the shared shipped model's weights: {changed[:5]}"


@pytest.fixture(scope="session")
def shipped_onnx(shipped, tmp_path_factory):
    """(path, metadata) of the shipped model exported to ONNX once per test run."""
    from bevgs.deploy.onnx_export import export_onnx

    path = tmp_path_factory.mktemp("onnx") / "shipped.onnx"
    meta = export_onnx(shipped.model, shipped.config, path, source=shipped.describe())
    return path, meta


@pytest.fixture(scope="session")
def synth_cfg():
    from bevgs.data.synth import SynthConfig

    # exact INS records: the tests that use it check geometry the records carry exactly
    return SynthConfig(sequences=2, frames=4, chunk=2, test_fraction=0.25, seed=3, ins_noise="off")


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory, synth_cfg):
    """A 2-sequence x 4-frame dataset (chunks of 2, one test chunk). Read-only for tests."""
    from bevgs.data.synth import write_dataset

    root = tmp_path_factory.mktemp("synth")
    write_dataset(root, synth_cfg)
    return root
