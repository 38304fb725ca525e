"""``flyinghand bench learning`` end to end at tiny sizes (the protocol the README's table and
the GPU run use): one demo, two training steps per space, one unseen trial each."""

import json

import pytest
from flyinghand.groundstation.cli import main

pytestmark = pytest.mark.slow


def test_bench_learning_runs_demos_training_and_eval_into_one_folder(tmp_path, capsys):
    out, figures = tmp_path / "runs", tmp_path / "learning.json"
    args = ["bench", "learning", "--tasks", "peg_in_hole", "--demos", "1", "--steps", "2"]
    args += ["--trials", "1", "--out", str(out), "--json", str(figures), "--no-progress"]
    args += ["--space", "ee,joint"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "| peg_in_hole_success_rate" in printed and f"runs: {out}" in printed
    f = json.loads(figures.read_text())
    assert f["peg_in_hole_demos_kept"] == 1 and f["peg_in_hole_train_steps"] == 2
    assert f["eval_seeds"] == "5000..5000"
    assert 0.0 <= f["peg_in_hole_success_rate"] <= 1.0
    assert f["peg_in_hole_peg_tip_to_axis_m_median"] >= 0.0
    assert all(f[f"peg_in_hole_{stage}_s"] > 0 for stage in ("demos", "train", "eval"))
    # The joint-space baseline on the same demo, side by side.
    assert f["spaces"] == "ee,joint" and "| peg_in_hole_joint_success_rate" in printed
    assert f["peg_in_hole_joint_train_steps"] == 2 and 0 <= f["peg_in_hole_joint_crash_rate"] <= 1
    assert 1 <= f["peg_in_hole_joint_command_lag_rows"] <= 25
    assert f["peg_in_hole_joint_peg_tip_to_axis_m_median"] >= 0.0
    for path in ("demos/meta/info.json", "run/best.pt", "run/train.json", "eval/trials.json"):
        assert (out / "peg_in_hole" / path).is_file(), path
    for path in ("run-joint/best.pt", "eval-joint/trials.json"):
        assert (out / "peg_in_hole" / path).is_file(), path


def test_bench_learning_refuses_bad_flags_before_flying(tmp_path, capsys):
    import torch

    base = ["bench", "learning", "--out", str(tmp_path / "x")]
    assert main([*base, "--tasks", "peg_in_hole,juggling"]) == 2
    assert "--tasks: unknown juggling" in capsys.readouterr().err
    assert main([*base, "--trials", "0"]) == 2
    assert "--trials must be >= 1, got 0" in capsys.readouterr().err
    assert main([*base, "--config", "huge"]) == 2
    assert "unknown ACT config 'huge'" in capsys.readouterr().err
    assert main([*base, "--space", "ee,task"]) == 2
    assert "unknown action space 'task'" in capsys.readouterr().err
    assert main([*base, "--space", "joint,joint"]) == 2
    assert "--space: 'joint,joint' names a space twice" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main([*base, "--config", "paper", "--device", "cuda"]) == 2
        assert "--device cuda: no CUDA device here" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # nothing was flown or written
