"""``geoprior predict`` / ``eval`` as 2 CPU processes on gloo give the files and tables of one process, and resume.

The workers set the torchrun environment (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT) and call
``geoprior.cli.main`` as ``torchrun -m geoprior`` would, forked so that they inherit the imported modules. Every
object is read through a wrapped reader that logs its folder, so a rerun shows which objects were really redone.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from helpers import FAST, free_port, run_cli, write_sphere_object

import geoprior.cli
import geoprior.cli.predict
import geoprior.eval.runner
from geoprior.distributed import Process, gather_all, setup_process, shard

WORLD = 2


def _worker(rank: int, port: int, argv: list[str], logs: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(WORLD), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    with open(Path(logs) / f"out{rank}", "w") as out, open(Path(logs) / f"err{rank}", "w") as err, \
            contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = geoprior.cli.main(argv)
    (Path(logs) / f"status{rank}").write_text(str(status))


def run_ranks(tmp_path: Path, *argv: object) -> list[tuple[int, str, str]]:
    """(status, stdout, stderr) of each of 2 ranks running ``geoprior argv...``."""
    logs = tmp_path / f"logs-{free_port()}"
    logs.mkdir()
    mp.start_processes(_worker, args=(free_port(), [str(a) for a in argv], str(logs)), nprocs=WORLD, join=True,
                       start_method="fork")
    return [(int((logs / f"status{r}").read_text()), (logs / f"out{r}").read_text(), (logs / f"err{r}").read_text())
            for r in range(WORLD)]


@pytest.fixture
def reads(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A function returning (and forgetting) the object folders read since its last call, by every process."""
    log = tmp_path / "reads.log"

    def logged(reader):
        def read(folder, **options):  # options: the reader's own (exclude)
            with open(log, "a") as handle:  # O_APPEND: lines of both ranks stay whole
                handle.write(Path(folder).name + "\n")
            return reader(folder, **options)
        return read

    monkeypatch.setattr(geoprior.cli.predict, "read_object", logged(geoprior.cli.predict.read_object))
    monkeypatch.setattr(geoprior.eval.runner, "read_object", logged(geoprior.eval.runner.read_object))

    def take() -> list[str]:
        names = sorted(log.read_text().split()) if log.exists() else []
        log.unlink(missing_ok=True)
        return names
    return take


@contextlib.contextmanager
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in the workers: identical float results
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _tree(root: Path) -> dict[str, object]:
    """relative path -> bytes (result.json: parsed, without its timing)."""
    files: dict[str, object] = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        if path.name == "result.json":
            record = json.loads(path.read_text())
            record.pop("time_s")
            files[str(path.relative_to(root))] = record
        else:
            files[str(path.relative_to(root))] = path.read_bytes()
    return files


def _dataset(root: Path) -> Path:
    for name in ("a.data", "b.data", "c.data"):
        write_sphere_object(root / name, num_images=3, size=(32, 40))
    bad = write_sphere_object(root / "d_bad.data", num_images=3, size=(32, 40))
    (bad / "L02.png").write_bytes(b"\x89PNG not really")
    return root


def test_predict_on_two_gloo_ranks_matches_one_process_and_resumes(tmp_path: Path, reads,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    data = _dataset(tmp_path / "data")
    options = ["--random-weights", *FAST, "--format", "npy"]
    with one_thread():
        single = run_cli(capsys, "predict", data, "-o", tmp_path / "single", *options)
    assert reads() == ["a.data", "b.data", "c.data", "d_bad.data"]
    ranks = run_ranks(tmp_path, "predict", data, "-o", tmp_path / "ddp", *options)
    assert reads() == ["a.data", "b.data", "c.data", "d_bad.data"]  # each object once, across the ranks

    assert single[0] == 1 and [status for status, _, _ in ranks] == [1, 1]  # the bad object fails everywhere
    assert _tree(tmp_path / "ddp") == _tree(tmp_path / "single")
    assert sorted((tmp_path / "ddp").iterdir()) == [tmp_path / "ddp" / n for n in ("a", "b", "c")]  # no leftovers
    # rank 0 prints the single process's summary; the last line names the failure and why
    assert ranks[0][1].splitlines()[-1] == single[1].splitlines()[-1]
    assert single[1].splitlines()[-1].startswith("mean MAE over 3 object(s): ")
    last = single[2].splitlines()[-1]
    assert ranks[0][2].splitlines()[-1] == last
    assert last.startswith("geoprior predict: 1 of 4 object(s) failed: d_bad.data (first: ") and "L02.png" in last
    printed = [line.split(":")[0] for _, out, _ in ranks for line in out.splitlines() if " -> " in line]
    assert sorted(printed) == ["a", "b", "c"]  # each rank reports the objects it did
    assert "b:" in ranks[1][1] and "a:" in ranks[0][1]  # rank r took objects r, r + 2, ...

    # Pre-empted job: one object's results are gone; the rerun redoes that object only (and retries the bad one).
    kept = {n: (tmp_path / "ddp" / n / "result.json").stat().st_mtime_ns for n in ("a", "c")}
    shutil.rmtree(tmp_path / "ddp" / "b")
    ranks = run_ranks(tmp_path, "predict", data, "-o", tmp_path / "ddp", *options)
    assert reads() == ["b.data", "d_bad.data"]
    assert {n: (tmp_path / "ddp" / n / "result.json").stat().st_mtime_ns for n in ("a", "c")} == kept
    assert _tree(tmp_path / "ddp") == _tree(tmp_path / "single")
    assert "2 of 4 object(s) had complete results" in ranks[0][1]
    assert "complete already, kept" in ranks[0][1] + ranks[1][1]


def test_eval_on_two_gloo_ranks_matches_one_process_and_resumes(tmp_path: Path, reads,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data"
    for name in ("a.data", "b.data", "c.data"):
        write_sphere_object(data / name, num_images=5, size=(32, 40))

    def argv(tag: str) -> list[object]:
        return ["eval", data, "--method", "woodham", "--k", "3,all", "--seed", "0,1", "--records",
                tmp_path / f"records-{tag}", "--json", tmp_path / f"{tag}.json", "--csv", tmp_path / f"{tag}.csv"]

    single = run_cli(capsys, *argv("single"))
    assert reads() == ["a.data", "b.data", "c.data"]
    ranks = run_ranks(tmp_path, *argv("ddp"))
    assert reads() == ["a.data", "b.data", "c.data"]
    assert single[0] == 0 and [status for status, _, _ in ranks] == [0, 0], ranks

    def summary(tag: str) -> dict:
        report = json.loads((tmp_path / f"{tag}.json").read_text())
        for entry in report["objects"].values():
            for run in entry["runs"]:
                run.pop("time_s")
        return report

    assert summary("ddp") == summary("single")
    assert [list(o["mae_by_k"]) for o in summary("ddp")["objects"].values()] == [["K=3", "K=all"]] * 3
    assert (tmp_path / "ddp.csv").read_text() == (tmp_path / "single.csv").read_text()
    assert ranks[0][1] == single[1] and "| object | K=3 | K=all |" in single[1]  # the printed table
    assert ranks[1][1] == ""  # only rank 0 prints the table
    assert sorted(p.name for p in (tmp_path / "records-ddp").iterdir()) == ["a.data.json", "b.data.json",
                                                                            "c.data.json"]

    # Rerun after losing one object's records (and the final files): only that object is evaluated again.
    records = tmp_path / "records-ddp"
    kept = {n: (records / n).stat().st_mtime_ns for n in ("a.data.json", "c.data.json")}
    (records / "b.data.json").unlink()
    (tmp_path / "ddp.json").unlink()
    (tmp_path / "ddp.csv").unlink()
    ranks = run_ranks(tmp_path, *argv("ddp"))
    assert reads() == ["b.data"]
    assert {n: (records / n).stat().st_mtime_ns for n in kept} == kept
    assert summary("ddp") == summary("single") and ranks[0][1] == single[1]
    assert "2 of 3 object(s) had complete records" in ranks[0][2]

    # Other settings never silently reuse records; --overwrite recomputes them all.
    status, _, stderr = run_cli(capsys, "eval", data, "--method", "woodham", "--k", "all", "--records", records)
    assert status == 1 and "other settings" in stderr and "--overwrite" in stderr
    assert reads() == []
    status, _, stderr = run_cli(capsys, "eval", data, "--method", "woodham", "--k", "all", "--records", records,
                                "--overwrite")
    assert status == 0, stderr
    assert reads() == ["a.data", "b.data", "c.data"]


def test_eval_failures_end_with_the_first_reason(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_sphere_object(tmp_path / "ds" / "s.data", num_images=3, lights=False)
    status, _, stderr = run_cli(capsys, "eval", tmp_path / "ds", "--method", "woodham", "--seed", "0,1")
    assert status == 1
    last = stderr.splitlines()[-1]
    assert last.startswith("geoprior eval: 2 of 2 run(s) failed: s (K=all, seed 0), s (K=all, seed 1) (first: ")
    assert "light_directions.txt" in last


def test_shard_and_gather_in_one_process() -> None:
    proc = setup_process("cpu")
    assert proc == Process(0, 1, torch.device("cpu"), False) and proc.is_main and not proc.distributed
    items = list("abcde")
    assert shard(items, proc) == list(enumerate(items))
    assert [i for i, _ in shard(items, Process(1, 2, torch.device("cpu"), False))] == [1, 3]
    assert gather_all([(1, "y"), (0, "x")], 2, proc) == ["x", "y"]
    with pytest.raises(RuntimeError, match=r"no result for item\(s\) \[1\]"):
        gather_all([(0, "x")], 2, proc)


def test_each_rank_gets_cuda_local_rank(monkeypatch: pytest.MonkeyPatch) -> None:
    chosen: list[torch.device] = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "set_device", chosen.append)
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert setup_process("auto").device == torch.device("cuda", 1) == chosen[-1]
    assert setup_process("cuda:0").device == torch.device("cuda", 0)  # an explicit index is kept
    monkeypatch.setenv("LOCAL_RANK", "2")
    with pytest.raises(RuntimeError, match="LOCAL_RANK 2 but only 2 CUDA device"):
        setup_process("cuda")


def test_predict_rerun_keeps_complete_redoes_incomplete_and_refuses_foreign(
        tmp_path: Path, reads, capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data"
    for name in ("a.data", "b.data", "c.data"):
        write_sphere_object(data / name, num_images=3, size=(24, 24))
    out = tmp_path / "out"
    options = ["--random-weights", *FAST]
    assert run_cli(capsys, "predict", data, "-o", out, *options)[0] == 0
    assert reads() == ["a.data", "b.data", "c.data"]
    (out / "b" / "inputs.png").unlink()  # incomplete: redone without --overwrite
    shutil.rmtree(out / "c")
    (out / "c").mkdir()
    (out / "c" / "mine.txt").write_text("not a geoprior result")  # not ours: never touched
    status, stdout, stderr = run_cli(capsys, "predict", data, "-o", out, *options)
    assert reads() == ["b.data"]
    assert status == 1 and "a: MAE" in stdout and "complete already, kept" in stdout
    assert (out / "b" / "inputs.png").is_file() and (out / "c" / "mine.txt").is_file()
    assert stderr.splitlines()[-1].startswith("geoprior predict: 1 of 3 object(s) failed: c.data (first: ")
    assert "holds no result of geoprior's" in stderr and "even with --overwrite" in stderr  # issue 32
    assert run_cli(capsys, "predict", data, "-o", out, *options, "--overwrite")[0] == 1
    assert sorted(p.name for p in (out / "c").iterdir()) == ["mine.txt"]
