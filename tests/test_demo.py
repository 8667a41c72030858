"""`fabslam demo` end to end on a short town (the default is 600 frames per session)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fabslam.cli.main import main


def test_demo_runs_everything_and_reports(tmp_path: Path, capsys) -> None:
    data = tmp_path / "demo"
    assert main(["-q", "demo", "--data", str(data), "--frames", "60"]) == 0
    table = capsys.readouterr().out
    assert "ATE VO (m)" in table and "map: components" in table
    out = data / "results"
    report = json.loads((out / "report.json").read_text())
    assert [s["session"] for s in report["sessions"]] == ["00", "01"]
    for s in report["sessions"]:
        assert s["lost_frames"] == 0
        assert s["ate_with_loops_m"] < 0.5
    for name in ("sessions/00/trajectory.kitti.txt", "sessions/01/plots/trajectory.png",
                 "map/map.json", "export/plots/map.png", "plots/precision_recall.png"):
        assert (out / name).is_file(), name
    assert report["map"]["closure_correctness"]["wrong"] == 0
    # A second demo reuses the town and the vocabulary instead of generating them again.
    assert main(["-q", "demo", "--data", str(data), "--frames", "60"]) == 0
    again = json.loads((out / "report.json").read_text())
    assert again["timings_s"]["data"] < report["timings_s"]["data"]
    assert [s["ate_vo_only_m"] for s in again["sessions"]] == [
        s["ate_vo_only_m"] for s in report["sessions"]
    ]


def test_demo_bad_arguments_exit_2() -> None:
    for argv in (["demo", "--frames", "-5"], ["demo", "--sessions", "0"], ["demo", "--bogus"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
