"""The status file under concurrent writers and after a kill mid-line."""

import multiprocessing as mp

from perfception.dataset.status import StatusLog, StatusRecord


def _writer(path, k, n):
    log = StatusLog(path)
    for i in range(n):
        log.append(StatusRecord(f"w{k}_{i}", "done", "", 0.1, {"payload": "x" * (i * 37 % 3000)}))


def test_concurrent_writers_never_interleave_lines(tmp_path):
    path = tmp_path / "status.jsonl"
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_writer, args=(path, k, 150)) for k in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
        assert p.exitcode == 0
    lines = path.read_text().splitlines()
    assert len(lines) == 600
    records = StatusLog(path).read()
    assert len(records) == 600 and len({r.id for r in records}) == 600
    assert all(r.metrics["payload"] == "x" * (int(r.id.split("_")[1]) * 37 % 3000) for r in records)


def test_a_line_cut_by_a_kill_is_skipped_and_never_swallows_the_next(tmp_path):
    path = tmp_path / "status.jsonl"
    log = StatusLog(path)
    log.append(StatusRecord("a", "failed", "boom"))
    with open(path, "a") as f:
        f.write('{"id": "b", "state": "do')  # a writer killed mid-line
    log.append(StatusRecord("c", "done"))
    assert [(r.id, r.state) for r in log.read()] == [("a", "failed"), ("c", "done")]
    log.append(StatusRecord("a", "done"))
    assert log.latest()["a"].state == "done"
    assert log.read()[0].host and log.read()[0].time > 0
