"""Training in several processes: global batches, loss weighting, DDP on gloo, rank 0 writes, the CLI."""

from __future__ import annotations

import io
import json
import os
import socket
import sys

import pytest
import torch
from torch import nn

from bevgs.config import get_preset
from bevgs.train import Trainer, distributed
from bevgs.train.geometry import GeometryTask
from bevgs.train.trainer import write_run_info


class Roads(torch.utils.data.Dataset):
    """Tiny geometry samples whose valid cells differ widely in number (10 % to 90 %), so
    that the processes' shares of a batch weigh differently in the global loss."""

    def __init__(self, n: int = 8):
        g = torch.Generator().manual_seed(0)
        self.items = []
        for i in range(n):
            img = torch.rand(3, 12, 24, generator=g)
            ele = 3 * img[0].mean() * torch.linspace(-1, 1, 164)[:, None].expand(164, 64).clone()
            valid = torch.rand(164, 64, generator=g) < 0.1 + 0.8 * i / (n - 1)
            self.items.append({"image": img, "K": torch.eye(3), "R_vert2cam": torch.eye(3), "ele_gt": ele,
                               "valid": valid})

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


class Tiny(nn.Module):
    """GeometryNet's interface, no BatchNorm (on the CPU BatchNorm cannot be synchronised)."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3, padding=1)
        self.head = nn.Conv2d(4, 1, 1)

    def forward(self, image, K, R_vert2cam):
        x = nn.functional.interpolate(torch.tanh(self.conv(image)), size=(164, 64), mode="bilinear")
        return {"elevation": 10 * self.head(x).squeeze(1)}


def cfg_of(epochs: int):
    cfg = get_preset("cpu")
    # 8 samples: 2 steps an epoch. At lr 1e-2 an unweighted mean of the two shares' losses
    # ends 1.5e-4 away from one process, the weighted one 1e-7.
    cfg.train.epochs, cfg.train.batch_size, cfg.train.lr = epochs, 4, 1e-2
    return cfg


def train_then_resume(run, log, resume_from=None):
    """One epoch into ``run``; then a second epoch, resumed from ``resume_from`` (default ``run``):
    (weights after epoch 1, after epoch 2, the second trainer)."""
    torch.manual_seed(0)
    first = Trainer(Tiny(), GeometryTask(), cfg_of(1), run, Roads(), device="cpu", log=log)
    first.fit()
    after_one = {k: v.clone() for k, v in first.model.state_dict().items()}
    torch.manual_seed(1)  # another init: the checkpoint must replace it
    again = Trainer(Tiny(), GeometryTask(), cfg_of(2), run, Roads(), device="cpu", log=log)
    again.resume(resume_from or run)
    res = again.fit()
    write_run_info(again, res, {}, 0.0, argv=["test"])
    return after_one, again.model.state_dict(), again


def ddp_worker(rank: int, world: int, port: int, tmp) -> None:
    """One of ``world`` gloo processes: the two-phase run into ``tmp/run<rank>``, the
    resume from rank 0's run; its weights, logs and output to ``tmp/rank<rank>.pt``."""
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank), "LOCAL_WORLD_SIZE": str(world)})
    torch.set_num_threads(1)
    sys.stdout = sys.stderr = out = io.StringIO()  # the progress bar and the epoch lines
    logs = []
    with distributed.session("cpu"):
        one, two, trainer = train_then_resume(tmp / f"run{rank}", logs.append, resume_from=tmp / "run0")
        torch.save({"one": one, "two": two, "logs": logs, "output": out.getvalue(), "world": trainer.world,
                    "history": trainer.history}, tmp / f"rank{rank}.pt")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------ batches


def test_global_batches_are_one_process_batches_cut_into_shares():
    n, batch, seed = 10, 4, 3
    data = list(range(n))
    for epoch in (0, 1):
        # what the trainer's loader drew before it trained in several processes
        g = torch.Generator().manual_seed(seed * 100003 + epoch)
        before = [b.tolist() for b in torch.utils.data.DataLoader(data, batch_size=batch, shuffle=True,
                                                                     drop_last=True, generator=g)]
        shares = []
        for rank in range(2):
            s = distributed.GlobalBatches(n, batch, seed, rank, 2)
            s.set_epoch(epoch)
            loader = torch.utils.data.DataLoader(data, batch_sampler=s, generator=s.generator)
            shares.append([b.tolist() for b in loader])
        assert len(before) == len(shares[0]) == 2
        assert [a + b for a, b in zip(*shares)] == before
        assert all(len(b) == 2 for b in shares[0] + shares[1])
        one = distributed.GlobalBatches(n, batch, seed)
        one.set_epoch(epoch)
        assert [b.tolist() for b in torch.utils.data.DataLoader(data, batch_sampler=one,
                                                                generator=one.generator)] == before
    short = [list(distributed.GlobalBatches(3, 4, 0, r, 2, drop_last=False)) for r in range(2)]
    assert [len(b[0]) for b in short] == [1, 2] and sorted(short[0][0] + short[1][0]) == [0, 1, 2]
    with pytest.raises(ValueError, match="cannot be shared"):
        distributed.GlobalBatches(1, 4, 0, 0, 2)


def test_a_global_batch_the_processes_cannot_share_is_refused():
    assert distributed.local_batch(8, 4) == 2
    with pytest.raises(ValueError, match=r"--batch-size 6 is the global batch.*divisible by 4"):
        distributed.local_batch(6, 4)


def test_geometry_loss_weight_is_the_valid_cells():
    batch = torch.utils.data.default_collate([Roads()[0], Roads()[7]])
    assert GeometryTask().loss_weight(batch) == float(batch["valid"].sum())


# ------------------------------------------------------------- processes


@pytest.mark.ddp
@pytest.mark.slow
def test_two_gloo_processes_train_as_one_process(tmp_path):
    """2 processes (gloo) on global batches of 4 give one process's weights, epoch 1 and after a
    resume; rank 0 alone writes and speaks."""
    import torch.multiprocessing as mp

    one_ref, two_ref, ref = train_then_resume(tmp_path / "ref", lambda *_: None)
    mp.spawn(ddp_worker, args=(2, free_port(), tmp_path), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(2))
    assert r0["world"] == 2
    diff = max(max((r0[phase][k] - ref_sd[k]).abs().max().item() for k in ref_sd)
               for phase, ref_sd in (("one", one_ref), ("two", two_ref)))
    print(f"max |w_2proc - w_1proc| = {diff:.3g}")
    assert diff < 1e-5, diff
    assert max((one_ref[k] - two_ref[k]).abs().max().item() for k in one_ref) > 1e-4  # epoch 2 trained
    for k in two_ref:  # DDP keeps the processes' weights identical
        torch.testing.assert_close(r1["two"][k], r0["two"][k], atol=0, rtol=0)
    # the same curves as one process: global losses, not rank 0's share
    for a, b in zip(ref.history["train"], r0["history"]["train"]):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5) and a["aae_cm"] == pytest.approx(b["aae_cm"], rel=1e-5)
    # rank 0 writes the run and speaks; rank 1 neither
    run0 = tmp_path / "run0"
    assert sorted(p.name for p in (run0 / "checkpoints").iterdir()) == ["epoch_001.pt", "epoch_002.pt", "last.pt"]
    assert (run0 / "stats" / "curves.json").is_file() and (run0 / "config.json").is_file()
    assert json.loads((run0 / "run.json").read_text())["processes"] == 2
    assert not (tmp_path / "run1").exists()
    assert any("resumed from" in m for m in r0["logs"]) and r1["logs"] == []
    assert "train geometry" in r0["output"] and "epoch 1/1" in r0["output"]
    assert "train geometry" not in r1["output"] and "epoch" not in r1["output"]


def test_a_process_of_several_that_did_not_join_the_group_is_refused(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(RuntimeError, match="has not joined"):
        Trainer(Tiny(), GeometryTask(), cfg_of(1), "/nonexistent-not-written", Roads(), device="cpu")


# ------------------------------------------------------- CPU limitations


@pytest.mark.slow
def test_amp_on_the_cpu_trains_in_float32_and_says_so():
    cfg = cfg_of(1)
    cfg.train.amp = True
    said = []
    t = Trainer(Tiny(), GeometryTask(), cfg, "/nonexistent-not-written", Roads(), device="cpu", log=said.append)
    assert t.amp is False
    assert said == ["note: mixed precision (amp) is only used on CUDA; training in float32"]


def test_batchnorm_is_synchronised_on_cuda_and_noted_on_the_cpu(monkeypatch):
    model = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4))
    assert distributed.sync_batchnorm(model, torch.device("cpu")) == (model, None)  # one process: as it is
    monkeypatch.setattr(distributed, "world_size", lambda: 2)
    same, note = distributed.sync_batchnorm(model, torch.device("cpu"))
    assert same is model and "SyncBatchNorm needs CUDA" in note
    synced, note = distributed.sync_batchnorm(model, torch.device("cuda"))  # converted without a GPU
    assert isinstance(synced[1], nn.SyncBatchNorm) and note is None
    assert synced[0].weight is model[0].weight
    assert distributed.sync_batchnorm(Tiny(), torch.device("cpu"))[1] is None


# -------------------------------------------------------------------- CLI


@pytest.mark.ddp
def test_nproc_runs_the_same_command_line_under_torchrun(monkeypatch):
    from bevgs.cli import main
    from bevgs.commands import train

    argv = ["train", "geometry", "--data", "d", "--out", "r", "--nproc", "2", "--batch-size", "8"]
    calls = []
    monkeypatch.setattr(sys, "argv", ["bevgs", *argv])
    monkeypatch.setattr(train, "start_torchrun", lambda args: calls.append(args) or 0)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    assert main(argv) == 0
    (args,) = calls
    assert (args.standalone, args.nproc_per_node, args.module, args.training_script) == (True, "2", True, "bevgs.cli")
    assert args.training_script_args == argv  # --nproc included: each process checks it against torchrun's count
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")  # one of torchrun's processes, which started 4
    assert main(argv) == 2 and len(calls) == 1
