"""`python -m runlog`: summary of a log, JSON lines of a topic, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

from runlog_types import TruthPole

from runlog import RunLogger, to_ns
from runlog.__main__ import main


def _log(path: Path, n: int = 50) -> None:
    with RunLogger(path, run={"seed": 9}) as log:
        for k in range(n):
            log.write(
                "/truth/pole", TruthPole(k * 0.01, [k, 0.0, 1.0], [], [], [], True), to_ns(k * 0.01)
            )
        log.event("done", to_ns(0.5))


def test_summary_and_topic_dump(tmp_path: Path, capsys) -> None:
    path = tmp_path / "a.mcap"
    _log(path)
    assert main([str(path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["complete"] and s["clock"] == "sim" and s["run"]["seed"] == 9
    assert s["topics"]["/truth/pole"]["count"] == 50
    assert s["topics"]["/truth/pole"]["last_s"] == to_ns(0.49) * 1e-9
    assert main([str(path), "--topic", "/truth/pole"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["data"]["p"][0] for x in lines] == list(range(50))
    assert main([str(path)]) == 0
    assert "/truth/pole" in capsys.readouterr().out


def test_unfinished_and_bad_files(tmp_path: Path, capsys) -> None:
    path = tmp_path / "a.mcap"
    _log(path, 2000)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    assert main([str(cut)]) == 0
    assert "UNFINISHED" in capsys.readouterr().out
    (tmp_path / "bad.mcap").write_text("nope")
    assert main([str(tmp_path / "bad.mcap")]) == 2
    assert "not an MCAP" in capsys.readouterr().err
