"""Shared fixtures: a tiny synthetic dataset in RSRD layout, generated once per test run."""

import os

# Spinning OpenMP threads slow torch and numba several-fold on a busy machine; set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "passive")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(2)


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
