"""Data-parallel training: synced batch norm against PyTorch's, and two gloo
ranks at batch 1 against one process at batch 2."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F

from perfception.learn.distributed import Ranks, SyncBatchNorm2d, convert_sync_batch_norm, synced_batch_norm
from testkit.data_paths import REPO
from tests.conftest import run_app


def test_synced_batch_norm_on_one_rank_is_pytorchs_with_its_gradients():
    torch.manual_seed(0)
    x = torch.randn(50, 4, dtype=torch.float64, requires_grad=True)
    w = torch.rand(4, dtype=torch.float64, requires_grad=True)
    b = torch.randn(4, dtype=torch.float64, requires_grad=True)
    rm, rv = torch.zeros(4, dtype=torch.float64), torch.ones(4, dtype=torch.float64)
    rm2, rv2 = rm.clone(), rv.clone()
    y = synced_batch_norm(x, w, b, rm, rv, 0.1, 1e-5, Ranks())
    ref = F.batch_norm(x, rm2, rv2, w, b, True, 0.1, 1e-5)
    torch.testing.assert_close(y, ref)
    torch.testing.assert_close((rm, rv), (rm2, rv2))  # running statistics as PyTorch keeps them
    cot = torch.randn_like(y)
    got = torch.autograd.grad((y * cot).sum(), (x, w, b))
    want = torch.autograd.grad((ref * cot).sum(), (x, w, b))
    for g, r in zip(got, want):
        torch.testing.assert_close(g, r)
    assert torch.autograd.gradcheck(lambda x_: synced_batch_norm(x_, w, b, None, None, 0.0, 1e-5, Ranks()), (x,))


def test_the_2d_networks_batch_norms_are_converted_in_place_keeping_their_state():
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4))
    before = {k: v.clone() for k, v in net.state_dict().items()}
    convert_sync_batch_norm(net, Ranks(0, 2))
    assert isinstance(net[1], SyncBatchNorm2d) and net[1].ranks.world == 2
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    # on one rank the synced norm is BatchNorm2d's
    x = torch.randn(2, 3, 8, 8)
    net[1].ranks = Ranks()
    ref = torch.nn.BatchNorm2d(4)
    ref.load_state_dict({k[2:]: v for k, v in before.items() if k.startswith("1.")})
    torch.testing.assert_close(net[1](net[0](x)), ref(net[0](x)))


@pytest.mark.slow  # three training programs, two of them under torchrun
def test_two_ranks_at_batch_1_take_the_steps_of_one_process_at_batch_2(room_scene, tmp_path):
    ds = tmp_path / "clouds"
    ds.mkdir()
    for name in ("a", "b", "c"):
        shutil.copy(next(room_scene.glob("*_vh_clean_2.labels.ply")), ds / f"{name}.labels.ply")
    common = "--features RGB --voxel-size 0.2 --steps 3 --split all --quiet --dtype float64 --lr 0.05".split()
    run_app("segment.py", "train", ds, "--out", tmp_path / "one", *common, "--batch-size", "2", check=True)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    cmd += [str(REPO / "apps" / "segment.py"), "train", str(ds), "--out", str(tmp_path / "two"), *common]
    proc = subprocess.run([*cmd, "--batch-size", "2"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    one = torch.load(tmp_path / "one" / "model.pt", weights_only=True)["model"]
    two = torch.load(tmp_path / "two" / "model.pt", weights_only=True)["model"]
    assert one.keys() == two.keys()
    for k in one:
        torch.testing.assert_close(two[k], one[k], rtol=0, atol=1e-6, msg=k)
    log_one = [json.loads(x) for x in (tmp_path / "one" / "train_log.jsonl").read_text().splitlines()]
    log_two = [json.loads(x) for x in (tmp_path / "two" / "train_log.jsonl").read_text().splitlines()]
    assert len(log_one) == len(log_two) == 3  # rank 0 alone wrote the log, once per step
    # the logged loss is the global batch's, and the steps moved it
    assert [e["loss"] for e in log_two] == pytest.approx([e["loss"] for e in log_one], rel=1e-9)
    assert log_one[0]["loss"] != log_one[-1]["loss"]
    assert json.loads((tmp_path / "two" / "config.json").read_text())["ranks"] == 2
