"""The typed report records of fabslam.app: their fields carry the values, `as_dict()` is the
JSON the commands print (keys present only where the old dicts had them)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fabslam.app.config import ConfigCheck, check_file, dump_defaults
from fabslam.app.evaluate import EvaluationSummary, evaluate_files
from fabslam.app.mapreport import ComponentAccuracy, MapAccuracy, SessionAccuracy
from fabslam.app.multisession import JoinReport
from fabslam.cli.main import main
from fabslam.core.geometry import make_pose
from fabslam.core.poses_io import write_kitti_poses


def test_map_accuracy_leaves_out_the_figures_without_ground_truth() -> None:
    acc = MapAccuracy(
        sessions=(SessionAccuracy(0, "a", 10, 0.25), SessionAccuracy(1, "b", 5)),
        components=(ComponentAccuracy((0,), 0.25, {"a": 0.25}), ComponentAccuracy((1,))),
    )
    assert acc.as_dict() == {
        "sessions": [{"session": 0, "name": "a", "frames": 10, "ate_alone_m": 0.25},
                     {"session": 1, "name": "b", "frames": 5}],
        "components": [{"sessions": [0], "ate_joint_m": 0.25,
                        "ate_joint_per_session_m": {"a": 0.25}},
                       {"sessions": [1]}],
    }


def test_join_report_needs_an_addition() -> None:
    with pytest.raises(ValueError, match="no additions"):
        JoinReport(())


def _straight(n: int, offset_x: float = 0.0) -> np.ndarray:
    """(n, 4, 4) poses 1 m apart along z, shifted by offset_x along x (m)."""
    return np.stack([make_pose(np.eye(3), np.array([offset_x, 0.0, float(i)]))
                     for i in range(n)])


def test_eval_prints_the_evaluation_record(tmp_path: Path, capsys) -> None:
    est, ref = tmp_path / "est.txt", tmp_path / "ref.txt"
    write_kitti_poses(est, _straight(20, offset_x=0.1))
    write_kitti_poses(ref, _straight(20))
    summary = evaluate_files(est, ref, align="none")
    assert isinstance(summary, EvaluationSummary)
    assert (summary.format_estimate, summary.format_reference) == ("kitti", "kitti")
    assert summary.metrics["ate_rmse_m"] == pytest.approx(0.1, abs=1e-9)
    assert summary.plot is None
    assert main(["eval", str(est), str(ref), "--align", "none"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(json.dumps(summary.as_dict()))
    assert list(printed)[:4] == ["estimate", "reference", "format_estimate", "format_reference"]
    assert list(printed)[-1] == "plot"


def test_config_check_names_the_sections_it_found(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "run.yaml"
    cfg.write_text(dump_defaults(("run", "optimize")))
    assert check_file(cfg) == ConfigCheck(cfg, ("run", "optimize"))
    assert check_file(cfg, "optimize").sections == ("optimize",)
    assert main(["config", "--check", str(cfg)]) == 0
    assert json.loads(capsys.readouterr().out) == {"config": str(cfg),
                                                    "sections": ["run", "optimize"]}
