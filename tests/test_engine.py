"""The training engine: determinism, resume, atomic checkpoints, NaN handling, DDP, selection."""

from __future__ import annotations

import json
import logging
import math
import multiprocessing
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch import nn
from torch.utils.data import Dataset, default_collate

from adapt.training import (
    StepBatchSampler,
    Trainer,
    TrainingError,
    WeightsError,
    load_checkpoint,
    load_weights,
    lr_factor,
    lr_groups,
    read_card,
    select_trainable,
)
from adapt.training import checkpoint as ckpt
from adapt.training.engine import replay_best
from synth.config import ConfigError

REPO = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent


# ----------------------------------------------------------------------------- tiny fixtures
class TinyModel(nn.Module):
    """y = head(dropout(tanh(lin(x)))); per-pair squared error, NaN where ``batch["bad"]``."""

    def __init__(self, d: int = 4, hidden: int = 8, dropout: float = 0.2, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.lin = nn.Linear(d, hidden)
        self.head = nn.Linear(hidden, 1)
        self.drop = nn.Dropout(dropout)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.5)

    def forward(self, batch):
        return {"y": self.head(self.drop(torch.tanh(self.lin(batch["x"])))).squeeze(-1)}

    def loss(self, pred, batch):
        err = (pred["y"] - batch["t"]) ** 2
        if "bad" in batch:
            err = torch.where(batch["bad"], torch.full_like(err, math.nan), err)
        return {"total": err, "abs": err.sqrt()}


class ToyData(Dataset):
    """Fixed inputs plus augmentation noise drawn from the *global* torch RNG."""

    def __init__(self, n: int = 24, d: int = 4, bad: tuple[int, ...] = (), noise: float = 0.05):
        g = torch.Generator().manual_seed(1)
        self.x = torch.randn(n, d, generator=g)
        self.t = self.x.sum(1).sin()
        self.bad, self.noise = set(bad), noise

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        x = self.x[i] + self.noise * torch.randn(self.x.shape[1])
        return {"x": x, "t": self.t[i], "bad": torch.tensor(i in self.bad)}


BASE = {
    "steps": 20,
    "batch_size": 4,
    "lr": 1e-2,
    "val_every": 0,
    "log_every": 5,
    "num_workers": 0,
    "progress": False,
    "seed": 3,
    # the tests below count validations and script their values; the step-0 validation has
    # its own test (test_starting_weights_stay_best_unless_beaten)
    "validate_at_start": False,
}


def conf(**kw):
    out = dict(BASE)
    out.update(kw)
    return out


def make(out_dir, model=None, data=None, validate=None, card=None, **kw):
    return Trainer(
        conf(**kw),
        model if model is not None else TinyModel(),
        data if data is not None else ToyData(),
        default_collate,
        out_dir,
        validate=validate,
        card=card,
    )


def weights(path) -> dict[str, torch.Tensor]:
    return load_file(str(path))


def assert_same(a: dict, b: dict, exact: bool = True, atol: float = 1e-6) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if exact:
            assert torch.equal(a[k], b[k]), k
        else:
            torch.testing.assert_close(a[k], b[k], atol=atol, rtol=1e-5, msg=k)


# ----------------------------------------------------------------------------- data order
def test_sampler_is_a_pure_function_of_seed_and_step():
    s = StepBatchSampler(10, 4, seed=7)
    late = StepBatchSampler(10, 4, seed=7, start=5, stop=8)
    assert [b for b in late] == [s.batch(5), s.batch(6), s.batch(7)]
    assert len(late) == 3
    # within an epoch (2 batches of 4 out of 10) no index repeats; epochs differ
    e0 = list(s.global_batch(0)) + list(s.global_batch(1))
    assert len(set(e0)) == 8
    assert list(s.global_batch(2)) != list(s.global_batch(0))
    # rank slices of the global batch
    r0 = StepBatchSampler(10, 4, seed=7, rank=0, world_size=2).batch(3)
    r1 = StepBatchSampler(10, 4, seed=7, rank=1, world_size=2).batch(3)
    assert [i for _, _, i in r0 + r1] == list(s.global_batch(3))
    assert [p for _, p, _ in r0 + r1] == [0, 1, 2, 3]
    # fewer samples than a batch
    tiny = StepBatchSampler(3, 4, seed=0)
    assert sorted(tiny.global_batch(0)[:3]) == [0, 1, 2]
    with pytest.raises(ValueError):
        StepBatchSampler(10, 3, seed=0, world_size=2)


# ----------------------------------------------------------------------------- resume
@pytest.mark.parametrize("num_workers", [0, 2])
def test_resume_equals_uninterrupted(tmp_path, num_workers):
    kw = {"l2sp": 0.5, "val_every": 5, "checkpoint_every": 0}
    validate = lambda m: {"loss": float(m.lin.weight.abs().sum())}  # noqa: E731
    full = make(tmp_path / "full", validate=validate, **kw)
    full.fit()
    ref = weights(tmp_path / "full" / "last.safetensors")

    # the first half with the other worker count: the data does not depend on it
    make(tmp_path / "split", validate=validate, steps=10, num_workers=2 - num_workers, **kw).fit()
    mid = load_checkpoint(tmp_path / "split")
    assert mid[0]["step"] == 10 and mid[2]["anchor"] is not None
    # a fresh model with other weights: resume must restore everything from the checkpoint
    t = make(
        tmp_path / "split",
        model=TinyModel(seed=99),
        validate=validate,
        num_workers=num_workers,
        **kw,
    )
    summary = t.fit(resume=True)
    assert summary["steps"] == 20 and summary["steps_this_run"] == 10
    assert_same(weights(tmp_path / "split" / "last.safetensors"), ref)
    # optimizer moments and RNG continue too: identical trainer state
    a = torch.load(tmp_path / "full" / "trainer_state.pt", weights_only=True)
    b = torch.load(tmp_path / "split" / "trainer_state.pt", weights_only=True)
    for k, v in a["optimizer"]["state"].items():
        assert torch.equal(v["exp_avg_sq"], b["optimizer"]["state"][k]["exp_avg_sq"])
    assert torch.equal(a["rng"][0]["torch"], b["rng"][0]["torch"])
    # the metrics log continues without gaps or duplicates
    rows = [json.loads(x) for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [5, 10, 15, 20]
    ref_rows = (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["loss"] for x in ref_rows] == [r["loss"] for r in rows]


def test_resume_refusals_and_fresh_start(tmp_path):
    make(tmp_path / "a", steps=2).fit()
    with pytest.raises(TrainingError, match="already holds a checkpoint"):
        make(tmp_path / "a", steps=4).fit()
    with pytest.raises(TrainingError, match="another set of parameters"):
        make(tmp_path / "a", steps=4, train_params=["head"]).fit(resume=True)
    # resume in an empty folder starts from step 0
    s = make(tmp_path / "b", steps=2).fit(resume=True)
    assert s["steps"] == 2 and s["steps_this_run"] == 2
    # resuming a finished run does nothing
    s = make(tmp_path / "b", steps=2).fit(resume=True)
    assert s["steps_this_run"] == 0


# ----------------------------------------------------------------------------- atomicity
class Crash(BaseException):
    pass


def test_crash_at_every_point_of_a_checkpoint_write(tmp_path, monkeypatch):
    """Crash before each fsync/replace/link/unlink of a checkpoint save: the previous checkpoint
    (or the new one, past the commit point) stays loadable and resume reaches the same weights."""
    kw = {"steps": 4, "checkpoint_every": 2, "l2sp": 0.1}
    make(tmp_path / "ref", **kw).fit()
    ref = weights(tmp_path / "ref" / "last.safetensors")
    make(tmp_path / "base", **{**kw, "steps": 2}).fit()

    real = {n: getattr(os, n) for n in ("fsync", "replace", "link", "unlink")}
    state = {"armed": False, "left": 0}

    def wrap(name):
        def f(*a, **k):
            if state["armed"]:
                if state["left"] == 0:
                    raise Crash(name)
                state["left"] -= 1
            return real[name](*a, **k)

        return f

    orig_save = ckpt.save_checkpoint

    def armed_save(*a, **k):
        state["armed"] = True
        try:
            return orig_save(*a, **k)
        finally:
            state["armed"] = False

    for n in real:
        monkeypatch.setattr(os, n, wrap(n))
    monkeypatch.setattr(ckpt, "save_checkpoint", armed_save)

    seen_steps = set()
    for k in range(200):
        run = tmp_path / f"run{k}"
        shutil.copytree(tmp_path / "base", run)
        state["left"] = k
        try:
            make(run, **kw).fit(resume=True)
            finished = True
        except Crash:
            finished = False
        state["left"] = 10**9  # no more crashes
        ptr, model_state, st = load_checkpoint(run)
        seen_steps.add(ptr["step"])
        assert st["step"] == ptr["step"] in (2, 4)
        for key in ("last", "state", "best"):
            if ptr.get(key):
                assert (run / ptr[key]).is_file()
        load_weights(run / "last.safetensors", TinyModel())  # top-level copy complete
        make(run, **kw).fit(resume=True)
        assert_same(weights(run / "last.safetensors"), ref)
        shutil.rmtree(run)
        if finished:
            break
    assert finished and k > 5 and seen_steps == {2, 4}


BIG = {"d": 64, "hidden": 256}


def _train_until_killed(out, kw):
    torch.set_num_threads(1)  # a forked child must not use the parent's thread pool
    make(out, model=TinyModel(**BIG), data=ToyData(d=BIG["d"]), **kw).fit(resume=True)
    os._exit(0)


class CrashAt(TinyModel):
    """TinyModel that crashes (like a killed process) at its ``n``-th training forward."""

    def __init__(self, n: int, **kw):
        super().__init__(**kw)
        self.n, self.calls = n, 0

    def forward(self, batch):
        if self.training:
            self.calls += 1
            if self.calls == self.n:
                raise Crash("killed")
        return super().forward(batch)


def test_a_run_resumed_mid_interval_scores_the_interval_as_an_uninterrupted_one(tmp_path):
    """A crash after a checkpoint_every checkpoint, mid validation interval: the resumed run
    goes on with the interval's training-loss sum (what best is chosen by without a validate)
    and its NaN streak, so its best and weights are an uninterrupted run's."""
    kw = {"steps": 8, "val_every": 8, "checkpoint_every": 2, "log_every": 2}
    with pytest.raises(Crash):
        make(tmp_path / "split", model=CrashAt(6, dropout=0.0), **kw).fit()
    resumed = make(tmp_path / "split", model=TinyModel(dropout=0.0), **kw).fit(resume=True)
    full = make(tmp_path / "full", model=TinyModel(dropout=0.0), **kw).fit()
    assert resumed["best"]["value"] == full["best"]["value"]
    assert_same(weights(tmp_path / "split" / "last.safetensors"),
                weights(tmp_path / "full" / "last.safetensors"))  # fmt: skip


def test_sigkill_during_checkpoint_writes(tmp_path):
    """SIGKILL a training subprocess (a checkpoint every step) at random moments, resume each time;
    the result equals an uninterrupted run."""
    kw = {"steps": 10**6, "checkpoint_every": 1, "l2sp": 0.1, "log_every": 50}
    out = tmp_path / "run"
    ctx = multiprocessing.get_context("fork")  # a fork: no second torch import
    rng = random.Random(0)
    steps, mid_write = [0], 0
    while len(steps) <= 4 or (mid_write < 3 and len(steps) <= 12):
        p = ctx.Process(target=_train_until_killed, args=(out, kw), daemon=True)
        p.start()
        try:
            t0 = time.time()
            while True:  # wait for a new checkpoint, then kill at a random moment
                ptr = ckpt.read_pointer(out) if (out / ckpt.POINTER).exists() else None
                if ptr and ptr["step"] > steps[-1]:
                    break
                assert p.is_alive(), "training subprocess died"
                assert time.time() - t0 < 60
                time.sleep(0.01)
            time.sleep(rng.uniform(0.0, 0.2))
        finally:
            p.kill()  # SIGKILL
            p.join()
        assert p.exitcode == -signal.SIGKILL
        ptr = ckpt.read_pointer(out)
        named = {ptr["last"], ptr["state"], ptr["best"]} - {None}
        leftovers = [f for f in (out / "checkpoints").iterdir()
                     if f.relative_to(out).as_posix() not in named]  # fmt: skip
        leftovers += list(out.glob(".*.tmp-*"))
        mid_write += bool(leftovers)
        ptr, _, st = load_checkpoint(out)
        assert st["step"] == ptr["step"] > steps[-1]
        steps.append(ptr["step"])
        load_weights(out / "last.safetensors", TinyModel(**BIG))  # complete (maybe 1 step old)
    assert mid_write >= 1, "no kill landed inside a checkpoint write"
    final = steps[-1] + 3
    make(out, model=TinyModel(**BIG), data=ToyData(d=BIG["d"]),
         **{**kw, "steps": final}).fit(resume=True)  # fmt: skip
    make(tmp_path / "ref", model=TinyModel(**BIG), data=ToyData(d=BIG["d"]),
         **{**kw, "steps": final, "checkpoint_every": 0}).fit()  # fmt: skip
    assert_same(weights(out / "last.safetensors"), weights(tmp_path / "ref" / "last.safetensors"))


# ----------------------------------------------------------------------------- NaN / inf
def test_nan_steps_are_skipped_with_a_warning(tmp_path, caplog):
    data = ToyData(bad=(5,))
    sampler = StepBatchSampler(len(data), 4, seed=BASE["seed"])
    bad_steps = [s for s in range(20) if 5 in sampler.global_batch(s)]
    assert bad_steps
    with caplog.at_level(logging.WARNING, logger="adapt.training"):
        summary = make(tmp_path, data=data, max_bad_steps=2).fit()
    assert summary["skipped_steps"] == len(bad_steps)
    msgs = [r.getMessage() for r in caplog.records if "skipped" in r.getMessage()]
    assert len(msgs) == len(bad_steps)
    assert f"step {bad_steps[0] + 1} skipped" in msgs[0]
    assert all(torch.isfinite(v).all() for v in weights(tmp_path / "last.safetensors").values())
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert sum(r["skipped"] for r in rows) == len(bad_steps)


def test_always_nan_stops_with_training_error(tmp_path):
    data = ToyData(bad=tuple(range(24)))
    with pytest.raises(TrainingError, match="lower lr") as e:
        make(tmp_path, data=data, max_bad_steps=3).fit()
    assert "4 consecutive steps" in str(e.value) and "amp=off" in str(e.value)
    assert ckpt.read_pointer(tmp_path) is None


# ----------------------------------------------------------------------------- DDP
DDP_SCRIPT = """
import os, sys
from pathlib import Path
sys.path.insert(0, {tests!r})
rank = int(os.environ["RANK"])
out = Path(sys.argv[1])
writes = []
def hook(event, args):
    if event == "open":
        path, mode, flags = args
        if mode is not None:
            writing = any(c in str(mode) for c in "wax+")
        else:
            writing = bool(flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND))
    elif event in ("os.rename", "os.link", "os.remove", "os.mkdir", "os.truncate"):
        path, writing = args[0], True
    else:
        return
    if writing and str(path).startswith(str(out)):
        writes.append((event, str(path)))
if rank != 0:
    sys.addaudithook(hook)
from test_engine import DDP_CONF, TinyModel, ToyData, make, ddp_validate
def run(where, resume=False, model=None, **kw):
    model = model or TinyModel(dropout=0.0)
    return make(out / where, model=model, data=ToyData(bad=(5,)), validate=ddp_validate,
                **{{**DDP_CONF, **kw}}).fit(resume=resume)
s = run("full")
run("split", steps=4)
run("split", resume=True, model=TinyModel(dropout=0.0, seed=9))
import json
Path(sys.argv[2], f"rank{{rank}}.json").write_text(json.dumps({{"writes": writes, "summary": s}}))
"""

DDP_CONF = {"steps": 8, "batch_size": 4, "val_every": 4, "log_every": 2, "l2sp": 0.1}


def ddp_validate(model):
    import torch.distributed as dist

    x = torch.linspace(-1, 1, 16).reshape(4, 4)
    rank = dist.get_rank() if dist.is_initialized() else 0
    if os.environ.get("VAL_LOG"):
        with open(Path(os.environ["VAL_LOG"]) / f"val-calls-rank{rank}", "a") as f:
            f.write("call\n")
    return {"loss": float(model({"x": x})["y"].pow(2).mean()), "rank": rank}


MATCHER_DDP_SCRIPT = """
import json, sys
from pathlib import Path
import numpy as np, torch
sys.path.insert(0, {tests!r})
torch.set_num_threads(1)
from synthetic_pairs import homography_pair
from adapt.pairs.rendered import collate
from adapt.models import get_matcher
from adapt.training import Trainer
from safetensors.torch import save_file
TINY = {{"size": "cpu-small", "dim": 64, "n_layers": 2, "sinkhorn_iters": 20}}
CONFS = {{"lightglue": {{}}, "omniglue": {{**TINY, "guidance": "none"}}, "superglue": TINY}}
class Pairs(torch.utils.data.Dataset):
    def __init__(self):
        rng = np.random.default_rng(0)
        self.items = [{{k: v[0] for k, v in homography_pair(rng, 40, 40).items()}}
                      for _ in range(4)]
    def __len__(self):
        return len(self.items)
    def __getitem__(self, i):
        return self.items[i]
out = Path(sys.argv[1])
for name, conf in CONFS.items():
    torch.manual_seed(0)
    model = get_matcher(name, conf)
    if name == "lightglue":
        save_file({{k: v.contiguous() for k, v in model.state_dict().items()}},
                  str(out / "lightglue-start.safetensors"))
    Trainer({{"steps": 2, "batch_size": 2, "val_every": 0, "log_every": 1, "num_workers": 0,
              "progress": False, "validate_at_start": False, "device": "cpu", "lr": 1e-3}},
            model, Pairs(), collate, out / name).fit()
"""


def test_torchrun_gloo_trains_every_matcher(tmp_path):
    """Each matcher trains under DDP: every trainable parameter gets a gradient on every rank
    (DDP stops at the second step otherwise), and the two processes give one process's weights."""
    script = tmp_path / "ddp_matchers.py"
    script.write_text(MATCHER_DDP_SCRIPT.format(tests=str(TESTS)))
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    env.pop("WORLD_SIZE", None)
    for where, launcher in (
        ("ddp", [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                 "--standalone"]),
        ("one", [sys.executable]),
    ):  # fmt: skip
        (tmp_path / where).mkdir()
        r = subprocess.run(launcher + [str(script), str(tmp_path / where)], env=env,
                           capture_output=True, text=True, timeout=240)  # fmt: skip
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    for name in ("lightglue", "omniglue", "superglue"):
        ddp, one = (weights(tmp_path / w / name / "last.safetensors") for w in ("ddp", "one"))
        # Adam moves each weight by about lr (1e-3) a step; reduction order across the two
        # processes changes the last float bits of the gradients, which Adam's first steps
        # amplify for weights whose gradient is near zero (LightGlue: 1e-4 measured)
        assert_same(ddp, one, exact=False, atol=3e-4)
    start = weights(tmp_path / "one" / "lightglue-start.safetensors")
    end = weights(tmp_path / "one" / "lightglue" / "last.safetensors")
    changed = {k for k in start if not torch.equal(start[k], end[k])}
    assert changed and not any(k.startswith("net.token_confidence.") for k in changed)


def test_torchrun_gloo_two_processes_equals_one(tmp_path):
    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT.format(tests=str(TESTS)))
    root, side = tmp_path / "ddp", tmp_path / "side"
    out = root / "full"
    side.mkdir()
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "VAL_LOG": str(side)}
    env.pop("WORLD_SIZE", None)
    r = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--standalone",
         str(script), str(root), str(side)],
        env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    r0 = json.loads((side / "rank0.json").read_text())
    r1 = json.loads((side / "rank1.json").read_text())
    assert r1["writes"] == []  # rank 1 wrote nothing into the output folder
    assert sorted(p.name for p in side.glob("val-calls-*")) == ["val-calls-rank0"]
    assert (side / "val-calls-rank0").read_text().count("call") == 4  # steps 4, 8; 4 | 8
    # resumed under DDP (rank 0 reads the checkpoint and broadcasts it): same weights
    assert_same(weights(root / "split" / "last.safetensors"), weights(out / "last.safetensors"))
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [ckpt.POINTER, ckpt.SUBDIR, ckpt.LAST, ckpt.BEST, ckpt.STATE, ckpt.CARD]
        + ["metrics.jsonl", "metrics.csv"]
    )
    assert r0["summary"]["world_size"] == 2
    assert r0["summary"]["last_val"]["rank"] == 0 == r1["summary"]["last_val"]["rank"]
    assert r0["summary"]["skipped_steps"] == r1["summary"]["skipped_steps"] > 0
    assert not list(out.glob("*rank*")) and not list(out.glob(".*tmp*"))

    single = make(tmp_path / "one", model=TinyModel(dropout=0.0), data=ToyData(bad=(5,)),
                  validate=ddp_validate, **DDP_CONF)  # fmt: skip
    s1 = single.fit()
    assert s1["skipped_steps"] == r0["summary"]["skipped_steps"]
    assert_same(
        weights(out / "last.safetensors"), weights(tmp_path / "one" / "last.safetensors"), False
    )
    rows2 = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    rows1 = [json.loads(x) for x in (tmp_path / "one" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows2] == [r["step"] for r in rows1]
    for a, b in zip(rows2, rows1):
        if b.get("loss") is not None:
            assert a["loss"] == pytest.approx(b["loss"], rel=1e-5)
    assert r0["summary"]["best"]["step"] == s1["best"]["step"]


# ----------------------------------------------------------------------------- best / last, card
def test_best_and_last_selection_and_card(tmp_path):
    scores = iter([3.0, 1.0, 2.0])
    snaps = {}

    def validate(model):
        assert not model.training and not torch.is_grad_enabled()
        snaps[len(snaps)] = {k: v.clone() for k, v in model.state_dict().items()}
        return {"score": next(scores), "loss": 0.0}

    t = make(tmp_path, validate=validate, steps=6, val_every=2, best_metric="score",
             card={"name": "toy", "steps": -1})  # fmt: skip
    s = t.fit()
    assert s["best"]["step"] == 4 and s["best"]["value"] == 1.0
    assert s["last_val"]["score"] == 2.0
    assert_same(weights(tmp_path / "best.safetensors"), snaps[1])
    assert_same(weights(tmp_path / "last.safetensors"), snaps[2])
    card = read_card(tmp_path)
    assert card["name"] == "toy" and card["steps"] == 6
    assert card["best"]["step"] == 4 and card["last_val"]["score"] == 2.0
    assert card["trainer_conf"]["best_metric"] == "score" and "commit" in card["git"]
    assert card["time"]["elapsed_s"] >= 0
    # only the files of the current checkpoint and of the previous one (the fallback) remain
    ptr = ckpt.read_pointer(tmp_path)
    kept = sorted(p.relative_to(tmp_path).as_posix() for p in (tmp_path / "checkpoints").iterdir())
    prev = ptr["previous"]
    assert kept == sorted({ptr["last"], ptr["state"], ptr["best"], prev["last"], prev["state"]})
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r.get("val/score") for r in rows if "val/score" in r] == [3.0, 1.0, 2.0]
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    for col in ("step", "time", "loss", "loss/abs", "lr", "data_wait_s", "data_frac", "val/score"):
        assert col in header
    assert 0.0 <= s["timings"]["data_wait_frac"] <= 1.0

    scores = iter([3.0, 1.0, 2.0])
    s = make(tmp_path / "max", validate=validate, steps=6, val_every=2, best_metric="score",
             best_mode="max").fit()  # fmt: skip
    assert s["best"]["step"] == 2
    scores = iter([3.0])
    with pytest.raises(TrainingError, match="not among the validation metrics"):
        make(tmp_path / "bad", validate=validate, steps=2, best_metric="auc").fit()


def test_starting_weights_stay_best_unless_beaten(tmp_path):
    """Do no harm: step 0 is validated first and stays `best` unless a checkpoint beats it
    strictly, whatever best_tolerance says."""

    def run(folder, values, **kw):
        scores = iter(values)
        snaps = {}

        def validate(model):
            snaps[len(snaps)] = {k: v.clone() for k, v in model.state_dict().items()}
            return {"score": next(scores)}

        t = make(folder, validate=validate, steps=2 * (len(values) - 1), val_every=2,
                 best_metric="score", best_mode="max", validate_at_start=True, **kw)  # fmt: skip
        start = {k: v.clone() for k, v in t.model.state_dict().items()}
        return t.fit(), snaps, start

    s, snaps, start = run(tmp_path / "harm", [50.0, 49.0, 48.5], best_tolerance=2.0)
    assert s["best"]["step"] == 0 and s["best"]["source"] == "validate (start)"
    assert_same(weights(tmp_path / "harm" / "best.safetensors"), start)
    rows = [json.loads(x) for x in (tmp_path / "harm" / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["step"] == 0 and rows[0]["val/score"] == 50.0
    s, snaps, _ = run(tmp_path / "help", [50.0, 52.0, 51.0], best_tolerance=2.0)
    assert s["best"]["step"] == 4  # beats the start; the tolerance then applies between steps
    assert_same(weights(tmp_path / "help" / "best.safetensors"), snaps[2])


def test_keep_validated_keeps_the_weights_of_every_validated_step_across_a_resume(tmp_path):
    """train.keep_validated: the weights of each validated step (the start included) stay in
    checkpoints/ and in the pointer's ``validated``, through pruning and a resume; without it
    only last, best and the fallback remain."""
    snaps = {}

    def validate(model):
        snaps[len(snaps)] = {k: v.clone() for k, v in model.state_dict().items()}
        return {"score": float(len(snaps))}

    kw = dict(val_every=2, best_metric="score", best_mode="min", validate_at_start=True)
    make(tmp_path, validate=validate, steps=4, keep_validated=True, **kw).fit()
    make(tmp_path, validate=validate, steps=8, keep_validated=True, **kw).fit(resume=True)
    ptr = ckpt.read_pointer(tmp_path)
    assert sorted(int(k) for k in ptr["validated"]) == [0, 2, 4, 6, 8]
    for i, step in enumerate((0, 2, 4, 6, 8)):
        assert_same(weights(tmp_path / ptr["validated"][str(step)]), snaps[i])
    # best (step 0: the lowest score) is one of them, and nothing else was left behind
    assert ptr["best"].startswith("checkpoints/best-00000000")
    files = {p.relative_to(tmp_path).as_posix() for p in (tmp_path / "checkpoints").iterdir()}
    named = {
        ptr["last"],
        ptr["state"],
        ptr["best"],
        *ptr["previous"].values(),
        *ptr["validated"].values(),
    }
    assert files == {f for f in named if isinstance(f, str) and f.startswith("checkpoints/")}

    snaps.clear()
    make(tmp_path / "off", validate=validate, steps=4, **kw).fit()
    ptr = ckpt.read_pointer(tmp_path / "off")
    assert "validated" not in ptr
    assert not list((tmp_path / "off" / "checkpoints").glob("validated-*"))


def test_best_tolerance_keeps_the_later_checkpoint_within_noise(tmp_path):
    def run(folder, values, **kw):
        scores = iter(values)
        snaps = {}

        def validate(model):
            snaps[len(snaps)] = {k: v.clone() for k, v in model.state_dict().items()}
            return {"score": next(scores)}

        s = make(folder, validate=validate, steps=2 * len(values), val_every=2,
                 best_metric="score", best_mode="max", **kw).fit()  # fmt: skip
        return s["best"], snaps

    # 44.8 -> 43.2 -> 43.2 (as the 30-instance run): without tolerance the first is kept
    best, _ = run(tmp_path / "strict", [44.8, 43.2, 43.2])
    assert best["step"] == 2 and best["top"] == 44.8
    best, snaps = run(tmp_path / "tol", [44.8, 43.2, 43.2], best_tolerance=2.0)
    assert best["step"] == 6 and best["value"] == 43.2 and best["top"] == 44.8
    assert_same(weights(tmp_path / "tol" / "best.safetensors"), snaps[2])
    # the tolerance is measured from the best value seen, so it cannot drift downwards
    best, _ = run(tmp_path / "drift", [44.8, 43.2, 41.6], best_tolerance=2.0)
    assert best["step"] == 4 and best["top"] == 44.8
    # a clearly better later value still wins and raises the top
    best, _ = run(tmp_path / "up", [40.0, 45.0, 43.5], best_tolerance=1.0)
    assert best["step"] == 4 and best["top"] == 45.0
    # min mode: lower is better, within tolerance above the lowest
    scores = iter([1.0, 1.05])
    s = make(tmp_path / "min", validate=lambda m: {"loss": next(scores)}, steps=4, val_every=2,
             best_tolerance=0.1).fit()  # fmt: skip
    assert s["best"]["step"] == 4
    with pytest.raises(ConfigError, match="best_tolerance"):
        make(tmp_path / "neg", best_tolerance=-1.0)


class WithIdle(TinyModel):
    """TinyModel with a parameter that never gets a gradient, between lin and head."""

    def __init__(self, frozen: bool, **kw):
        super().__init__(dropout=0.0, **kw)
        head = self.head
        del self.head
        self.idle = nn.Linear(2, 2)
        nn.init.zeros_(self.idle.weight), nn.init.zeros_(self.idle.bias)
        self.head = head
        self.idle.requires_grad_(not frozen)


@pytest.mark.parametrize("lr_factors", [{}, {"head": 10.0}])
def test_resume_after_the_model_freezes_a_parameter_it_never_trained(tmp_path, lr_factors):
    """A checkpoint saved while a never-used parameter was trainable (LightGlue's early-exit
    heads before they were frozen) resumes in the model that now freezes it, exactly as an
    uninterrupted run of that model; a parameter that was trained is still refused."""
    kw = dict(steps=8, val_every=4, lr_factors=lr_factors)
    make(tmp_path / "split", model=WithIdle(frozen=False), **{**kw, "steps": 4}).fit()
    make(tmp_path / "split", model=WithIdle(frozen=True, seed=5), **kw).fit(resume=True)
    make(tmp_path / "full", model=WithIdle(frozen=True), **kw).fit()
    assert_same(weights(tmp_path / "split" / "last.safetensors"),
                weights(tmp_path / "full" / "last.safetensors"))  # fmt: skip
    make(tmp_path / "trained", model=TinyModel(dropout=0.0), **{**kw, "steps": 4}).fit()
    frozen_head = TinyModel(dropout=0.0)
    frozen_head.head.requires_grad_(False)
    with pytest.raises(TrainingError, match="another set of parameters"):
        make(tmp_path / "trained", model=frozen_head, steps=8, val_every=4).fit(resume=True)


def test_grad_clip_bounds_the_gradient_the_optimizer_sees(tmp_path):
    """train.grad_clip caps the total gradient norm each update uses (0 = off); the logged
    grad_norm is the norm before clipping, as in glue-factory."""
    seen: dict[float, list[float]] = {}
    for clip in (0.05, 0.0):
        t = make(tmp_path / str(clip), steps=6, log_every=1, grad_clip=clip)
        norms = seen.setdefault(clip, [])

        def record(optimizer, args, kwargs, _norms=norms, _params=t.params):
            grads = [p.grad for _, p in _params if p.grad is not None]
            _norms.append(float(torch.linalg.vector_norm(torch.stack(
                [torch.linalg.vector_norm(g) for g in grads]))))  # fmt: skip

        t.optimizer.register_step_pre_hook(record)
        t.fit()
        logged = [json.loads(x)["grad_norm"] for x in
                  (tmp_path / str(clip) / "metrics.jsonl").read_text().splitlines()
                  if "grad_norm" in json.loads(x)]  # fmt: skip
        if clip:
            assert max(norms) <= clip * (1 + 1e-5) and max(logged) > clip
        else:
            assert norms == pytest.approx(logged, rel=1e-5)


def test_mixed_precision_is_cuda_only(tmp_path, caplog):
    """amp: auto / bf16 / fp16 resolve to no autocast on a CPU run (and say so when asked for)."""
    for amp in ("auto", "bf16", "fp16", "off"):
        with caplog.at_level(logging.INFO, logger="adapt.training"):
            t = make(tmp_path / amp, steps=1, amp=amp, device="cpu")
        assert t.amp_dtype is None and t.amp_name == "off"
        assert ("only used on CUDA" in caplog.text) == (amp in ("bf16", "fp16"))
        caplog.clear()


def test_without_validate_the_lowest_training_loss_is_best_whatever_best_mode(tmp_path):
    """The training loss stands in for a missing validation; a recipe's ``best_mode: max``
    (meant for its validation F1) must not make the highest loss best."""
    by_loss = make(tmp_path / "min", steps=20, val_every=5).fit()["best"]
    by_f1 = make(tmp_path / "max", steps=20, val_every=5, best_metric="f1", best_mode="max")
    best = by_f1.fit()["best"]
    assert (best["step"], best["value"]) == (by_loss["step"], by_loss["value"])
    assert best["step"] > 5 and best["source"] == "train_loss (no validate given)"


def test_a_nan_validation_metric_is_written_as_null(tmp_path):
    """A validation with no matches has no precision (NaN): the run goes on, the card, the
    pointer and the metrics hold null for it, and NaN in the selection metric is never best."""
    values = iter([(40.0, math.nan), (math.nan, math.nan), (41.0, 0.5)])

    def validate(model):
        score, precision = next(values)
        return {"score": score, "precision": precision}

    s = make(tmp_path, validate=validate, steps=4, val_every=2, best_metric="score",
             best_mode="max", validate_at_start=True).fit()  # fmt: skip
    assert s["best"]["step"] == 4 and s["best"]["value"] == 41.0
    card = json.loads((tmp_path / ckpt.CARD).read_text())
    assert card["last_val"]["precision"] == 0.5
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    val = [r for r in rows if "val/score" in r]
    assert [r["val/score"] for r in val] == [40.0, None, 41.0]
    assert val[0]["val/precision"] is None
    assert ckpt.read_pointer(tmp_path)["step"] == 4


def test_replay_best_reaches_the_trainers_choice(tmp_path):
    """The rule replayed on logged values picks what the trainer picked one value at a time,
    for every tolerance and both modes (random value sequences, some with a NaN)."""
    rng = random.Random(0)
    for trial in range(200):
        values = [round(rng.uniform(30, 50), 1) for _ in range(rng.randint(2, 6))]
        if rng.random() < 0.2:  # a diverged validation: never best, moves nothing
            values[rng.randrange(1, len(values))] = math.nan
        tol, mode = rng.choice([0.0, 1.0, 2.0, 5.0]), rng.choice(["max", "min"])
        t = make(tmp_path / str(trial), validate=lambda m: {})
        t.best.update(value=values[0], step=0, top=values[0], start_value=values[0])
        t.conf.update(best_metric="s", best_mode=mode, best_tolerance=tol)
        for step, v in enumerate(values[1:], start=1):
            t.step = step
            t._update_best({"s": v}, None)
        replayed = replay_best(list(enumerate(values)), mode, tol)
        assert (replayed["step"], replayed["top"]) == (t.best["step"], t.best["top"]), values
    with pytest.raises(ValueError, match="step 0"):
        replay_best([(2, 1.0)], "max", 0.0)


def test_a_changed_selection_rule_rechooses_best_among_kept_weights_on_resume(tmp_path, caplog):
    """Resuming a finished run with another best_tolerance trains nothing: best moves to the
    kept weights of the step the new rule picks from the logged values, the pointer, state and
    card say so, and a further resume keeps it. Without kept weights it is refused."""
    values = [40.0, 45.0, 44.0, 43.5]  # steps 0, 2, 4, 6: strict keeps 2, tolerance 2 keeps 6
    snaps = {}

    def validate(model):
        snaps[len(snaps)] = {k: v.clone() for k, v in model.state_dict().items()}
        return {"score": values[len(snaps) - 1]}

    kw = dict(steps=6, val_every=2, best_metric="score", best_mode="max", keep_validated=True,
              validate_at_start=True)  # fmt: skip
    assert make(tmp_path, validate=validate, **kw).fit()["best"]["step"] == 2
    last = weights(tmp_path / "last.safetensors")
    n_rows = len((tmp_path / "metrics.jsonl").read_text().splitlines())
    with caplog.at_level(logging.WARNING, logger="adapt.training.engine"):
        s = make(tmp_path, validate=validate, best_tolerance=2.0, **kw).fit(resume=True)
    assert s["steps_this_run"] == 0 and len(snaps) == 4  # no training, no validation
    assert s["best"]["step"] == 6 and s["best"]["value"] == 43.5 and s["best"]["top"] == 45.0
    assert "chosen again" in s["best"]["source"] and "best_tolerance 0.0 -> 2.0" in caplog.text
    assert_same(weights(tmp_path / "best.safetensors"), snaps[3])
    assert_same(weights(tmp_path / "last.safetensors"), last)
    ptr = ckpt.read_pointer(tmp_path)
    assert ptr["best"] == ptr["validated"]["6"] and ptr["best_step"] == 6
    card = json.loads((tmp_path / "card.json").read_text())
    assert card["best"]["step"] == 6 and card["trainer_conf"]["best_tolerance"] == 2.0
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == n_rows
    # back to strict: step 2 again; a resume at the same rule changes nothing
    assert make(tmp_path, validate=validate, **kw).fit(resume=True)["best"]["step"] == 2
    assert_same(weights(tmp_path / "best.safetensors"), snaps[1])
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="adapt.training.engine"):
        assert make(tmp_path, validate=validate, **kw).fit(resume=True)["best"]["step"] == 2
    assert "chosen again" not in caplog.text

    snaps.clear()
    off = {**kw, "keep_validated": False}
    make(tmp_path / "off", validate=validate, **off).fit()
    with pytest.raises(TrainingError, match="keep_validated was off"):
        make(tmp_path / "off", validate=validate, best_tolerance=2.0, **off).fit(resume=True)


# ----------------------------------------------------------------------------- schedule
def test_lr_schedule_values(tmp_path):
    sched = {"type": "exp", "decay": 0.9, "start": 5, "warmup": 0}
    assert [lr_factor(sched, s) for s in (0, 3, 5)] == [1.0, 1.0, 1.0]
    assert lr_factor(sched, 7) == pytest.approx(0.81)
    warm = {"type": "constant", "decay": 0.9, "start": 0, "warmup": 4}
    assert [lr_factor(warm, s) for s in range(6)] == [0.25, 0.5, 0.75, 1.0, 1.0, 1.0]
    both = {"type": "exp", "decay": 0.5, "start": 2, "warmup": 2}
    assert [lr_factor(both, s) for s in range(5)] == [0.5, 1.0, 1.0, 0.5, 0.25]

    make(tmp_path, steps=8, log_every=1, lr_schedule=sched).fit()
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    # the row of step s (1-based) reports the lr of that update (0-based step s - 1)
    assert [r["lr"] for r in rows] == pytest.approx([1e-2 * lr_factor(sched, s) for s in range(8)])
    with pytest.raises(ConfigError, match="lr_schedule.type"):
        make(tmp_path / "x", lr_schedule={"type": "cosine"})
    with pytest.raises(ConfigError, match="unknown config key"):
        make(tmp_path / "x", learning_rate=1.0)


# ----------------------------------------------------------------------------- trainable params
def test_train_params_filter_and_frozen_params(tmp_path):
    init = TinyModel().state_dict()
    m = TinyModel()
    m.lin.bias.requires_grad_(False)  # frozen by the caller
    t = make(tmp_path / "a", model=m, steps=5, weight_decay=0.1, l2sp=0.1)
    assert "lin.bias" not in t.param_names
    t.fit()
    w = weights(tmp_path / "a" / "last.safetensors")
    assert torch.equal(w["lin.bias"], init["lin.bias"])
    assert not torch.equal(w["lin.weight"], init["lin.weight"])

    for i, spec in enumerate((["head"], [r"head\..*"], "head")):
        d = tmp_path / f"b{i}"
        make(d, steps=5, train_params=spec, weight_decay=0.1).fit()
        w = weights(d / "last.safetensors")
        assert torch.equal(w["lin.weight"], init["lin.weight"])
        assert torch.equal(w["lin.bias"], init["lin.bias"])
        assert not torch.equal(w["head.weight"], init["head.weight"])

    layers = nn.Sequential(*[nn.Linear(2, 2) for _ in range(11)])
    names = [n for n, _ in select_trainable(layers, ["1"])]
    assert names == ["1.weight", "1.bias"]  # not 10.*
    assert not layers[10].weight.requires_grad
    with pytest.raises(ConfigError, match="matches no parameter"):
        select_trainable(TinyModel(), ["decoder"])
    frozen = TinyModel().requires_grad_(False)
    with pytest.raises(ConfigError, match="no trainable parameter"):
        select_trainable(frozen, "all")


def test_lr_factors_groups_resume_and_errors(tmp_path):
    groups = lr_groups(list(TinyModel().named_parameters()), {"head": 10})
    assert [(f, [n for n, _ in g]) for f, g in groups] == [
        (1.0, ["lin.weight", "lin.bias"]),
        (10.0, ["head.weight", "head.bias"]),
    ]
    assert len(lr_groups(list(TinyModel().named_parameters()), {})) == 1
    # the first matching entry wins (a regex entry here), and a factor of 1 joins the others
    first = lr_groups(list(TinyModel().named_parameters()), {r".*bias": 1, "head": 3})
    assert [(f, [n for n, _ in g]) for f, g in first] == [
        (1.0, ["lin.weight", "lin.bias", "head.bias"]),
        (3.0, ["head.weight"]),
    ]

    t = make(tmp_path / "x", lr_factors={"head": 10})
    assert [g["lr"] for g in t.optimizer.param_groups] == pytest.approx([1e-2, 1e-1])
    # ten times the lr moves the head further from the same start than one lr does
    init = TinyModel().state_dict()
    drift = {}
    for name, factors in (("one", {}), ("ten", {"head": 10})):
        make(tmp_path / name, steps=5, lr_factors=factors).fit()
        w = weights(tmp_path / name / "last.safetensors")
        drift[name] = {k: float((w[k] - init[k]).norm()) for k in ("lin.weight", "head.weight")}
    assert drift["ten"]["head.weight"] > 3 * drift["one"]["head.weight"]

    # a resumed run with lr_factors is the uninterrupted one, bit for bit
    sched = {"type": "exp", "decay": 0.9, "start": 2, "warmup": 2}
    kw = {"lr_factors": {"head": 10}, "lr_schedule": sched}
    make(tmp_path / "full", steps=10, **kw).fit()
    make(tmp_path / "cut", steps=4, **kw).fit()
    make(tmp_path / "cut", steps=10, **kw).fit(resume=True)
    full, cut = (
        weights(tmp_path / "full" / "last.safetensors"),
        weights(tmp_path / "cut" / "last.safetensors"),
    )
    assert all(torch.equal(full[k], cut[k]) for k in full)
    with pytest.raises(TrainingError, match="resume with the lr_factors it was trained with"):
        make(tmp_path / "cut", steps=12).fit(resume=True)

    with pytest.raises(ConfigError, match="matches no trained parameter"):
        make(tmp_path / "y", lr_factors={"decoder": 10})
    with pytest.raises(ConfigError, match="must be a positive number"):
        make(tmp_path / "y", lr_factors={"head": 0})
    with pytest.raises(ConfigError, match="must be a positive number"):
        make(tmp_path / "y", lr_factors={"head": "fast"})
    # frozen by train_params, the head cannot have a factor
    with pytest.raises(ConfigError, match="matches no trained parameter"):
        make(tmp_path / "y", train_params=["lin"], lr_factors={"head": 10})


# ----------------------------------------------------------------------------- weights helper
def test_load_weights_errors(tmp_path):
    m = TinyModel()
    ckpt.save_weights(tmp_path / "w.safetensors", m.state_dict())
    other = TinyModel(seed=5)
    load_weights(tmp_path / "w.safetensors", other)
    assert_same(other.state_dict(), m.state_dict())
    with pytest.raises(WeightsError, match="shape mismatches"):
        load_weights(tmp_path / "w.safetensors", TinyModel(hidden=6))
    sd = dict(m.state_dict())
    sd["extra"] = torch.zeros(1)
    del sd["head.bias"]
    ckpt.save_weights(tmp_path / "x.safetensors", {f"module.{k}": v for k, v in sd.items()})
    with pytest.raises(WeightsError, match="missing in file.*head.bias"):
        load_weights(tmp_path / "x.safetensors", TinyModel())
    res = load_weights(tmp_path / "x.safetensors", TinyModel(), strict=False)
    assert res == {"missing": ["head.bias"], "unexpected": ["extra"]}
    with pytest.raises(FileNotFoundError):
        load_weights(tmp_path / "nope.safetensors", m)
    # tied weights are saved (safetensors refuses shared memory)
    tied = nn.Sequential(nn.Linear(3, 3), nn.Linear(3, 3))
    tied[1].weight = tied[0].weight
    ckpt.save_weights(tmp_path / "t.safetensors", tied.state_dict())
    assert set(load_file(str(tmp_path / "t.safetensors"))) == set(tied.state_dict())


# ----------------------------------------------------------------------------- tensorboard
def test_tensorboard_used_when_importable(tmp_path, monkeypatch):
    import types

    calls = []

    class FakeWriter:
        def __init__(self, log_dir, purge_step=None):
            calls.append(("init", log_dir, purge_step))

        def add_scalar(self, tag, value, step):
            calls.append(("scalar", tag, step))

        def flush(self):
            pass

        def close(self):
            calls.append(("close",))

    fake = types.ModuleType("torch.utils.tensorboard")
    fake.SummaryWriter = FakeWriter
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    make(tmp_path, steps=4, log_every=2).fit()
    make(tmp_path, steps=6, log_every=2).fit(resume=True)
    assert calls[0] == ("init", str(tmp_path / "tensorboard"), None)
    assert ("init", str(tmp_path / "tensorboard"), 4) in calls
    assert ("scalar", "loss", 2) in calls and ("scalar", "loss", 6) in calls
    assert ("scalar", "data_frac", 4) in calls and calls[-1] == ("close",)


def test_interpolate_weights_mixes_floats_and_keeps_the_rest_from_the_fine_tune():
    from adapt.training.optim import interpolate_weights

    start = {"w": torch.zeros(2, 3), "n": torch.tensor(1)}
    tuned = {"w": torch.ones(2, 3, dtype=torch.float16), "n": torch.tensor(7)}
    mixed = interpolate_weights(start, tuned, 0.25)
    assert mixed["w"].dtype == torch.float16
    assert torch.allclose(mixed["w"].float(), torch.full((2, 3), 0.25))
    assert mixed["n"].item() == 7
    assert torch.equal(interpolate_weights(start, tuned, 1.0)["w"], tuned["w"])
    assert torch.equal(interpolate_weights(start, tuned, 0.0)["w"].float(), start["w"])
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        interpolate_weights(start, tuned, 1.5)
    with pytest.raises(ValueError, match="keys: n"):
        interpolate_weights({"w": start["w"]}, tuned, 0.5)
    with pytest.raises(ValueError, match="shape: w"):
        interpolate_weights({"w": torch.zeros(3), "n": start["n"]}, tuned, 0.5)


def test_average_weights_is_the_weighted_mean_of_the_floats():
    from adapt.training.optim import average_weights

    states = [{"w": torch.full((2,), float(v)), "n": torch.tensor(v)} for v in (1, 2, 6)]
    uniform = average_weights(states)
    assert torch.allclose(uniform["w"], torch.full((2,), 3.0))
    assert uniform["n"].item() == 6  # not a float: taken from the last state
    weighted = average_weights(states, [0.5, 0.5, 0.0])
    assert torch.allclose(weighted["w"], torch.full((2,), 1.5))
    with pytest.raises(ValueError, match="sum to 1"):
        average_weights(states, [0.5, 0.5, 0.5])
    with pytest.raises(ValueError, match="2 weights for 3"):
        average_weights(states, [0.5, 0.5])
    with pytest.raises(ValueError, match="at least one"):
        average_weights([])
    with pytest.raises(ValueError, match="shape: w"):
        average_weights([{"w": torch.zeros(3), "n": torch.tensor(0)}, states[0]])


def test_validation_history_reads_each_validated_step_once(tmp_path):
    from adapt.training.metrics_log import validation_history

    assert validation_history(tmp_path) == []
    rows = [{"step": 0, "val/acc": 1.0}, {"step": 5, "loss": 2.0}, {"step": 10, "val/acc": 2.0},
            {"step": 10, "val/acc": 3.0, "val/threshold": 0.1}]  # fmt: skip
    text = "".join(json.dumps(r) + "\n" for r in rows) + '{"step": 20, "val/a'  # cut by a kill
    (tmp_path / "metrics.jsonl").write_text(text)
    assert validation_history(tmp_path) == [
        {"step": 0, "acc": 1.0},
        {"step": 10, "acc": 3.0, "threshold": 0.1},
    ]
