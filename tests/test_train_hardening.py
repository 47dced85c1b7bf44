"""Hardening of ``sp-gym train`` and ``sp-gym evaluate`` (``sp_gym.training``; issue 15,
items 2, 5, 6, 10):

* a finished run directory survives a failing or a second command byte for byte (``--overwrite``
  is the only way to replace it; arguments are validated before anything is deleted);
* ``--resume`` refuses arguments that differ from the run's ``config.json``, keeps the earlier
  ``progress.csv`` rows (moved aside as ``progress.csv.1``) and ``--checkpoint-freq 0`` writes no
  checkpoint;
* ``evaluate.py`` refuses a ``normalize: true`` run whose statistics file is missing;
* bad user input: one line ``<script>: error: ...`` on stderr, exit status 2, no traceback.

The scripts run in-process through ``main(argv)`` (the command-line entry, which returns 2 on
bad input) and, for the exit status and stderr of the script itself, as subprocesses.
"""

from __future__ import annotations

import csv
import importlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
train_script = importlib.import_module("sp_gym.training.train")
evaluate_script = importlib.import_module("sp_gym.training.evaluate")

TOY = "sp_gym/Toy-v0"
ARM = "sp_gym/ArmMotor-v0"
PLANT = "sp_gym/PlantOptimizer-v0"
# PPO rollouts of 2 envs x 50 steps = 100 steps per progress.csv row
PPO_HP = {
    "n_envs": 2, "normalize": True, "policy": "MlpPolicy", "n_steps": 50, "batch_size": 50,
    "n_epochs": 2, "learning_rate": 3.0e-4, "gamma": 0.98, "gae_lambda": 0.95,
    "policy_kwargs": "dict(net_arch=[16, 16], log_std_init=-1.0)",
}
FAST = ["--no-progress-bar", "--threads", "1"]


def write_hp(path: Path) -> Path:
    path.write_text(yaml.safe_dump({TOY: PPO_HP, ARM: PPO_HP, PLANT: PPO_HP}))
    return path


def base_argv(out: Path, hp: Path) -> list[str]:
    return ["--env", TOY, "--algo", "ppo", "--filter", "qp", "--eps", "0.05", "--seed", "1",
            "--out", str(out), "--hyperparams", str(hp), *FAST]


def snapshot(out: Path) -> dict[str, bytes]:
    """Every file under ``out``, by relative path, with its bytes."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def train(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[Any, str, str]:
    """``train.main(argv)`` with the toy's episodes cut to 20 steps (fast evaluations): its
    return value, or the exception it raised (so that a test checks the run directory first)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(gym.envs.registration.registry[TOY], "max_episode_steps", 20)
        try:
            rc = train_script.main(argv)
        except (Exception, SystemExit) as exc:  # noqa: BLE001
            rc = exc
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def one_line_error(err: str, prog: str) -> str:
    assert "Traceback" not in err
    line = err.strip()
    assert "\n" not in line, err
    assert line.startswith(f"{prog}: error: "), err
    return line


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A finished tiny PPO run: model, statistics, best model (evaluated every 100 steps),
    checkpoints at 200 and 400, progress rows at 100 ... 300."""
    base = tmp_path_factory.mktemp("hardening")
    hp = write_hp(base / "hp.yaml")
    out = base / "run"
    argv = [*base_argv(out, hp), "--timesteps", "300", "--eval-freq", "100",
            "--eval-episodes", "1", "--checkpoint-freq", "200"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(gym.envs.registration.registry[TOY], "max_episode_steps", 20)
        assert train_script.main(argv) == 0
    for name in ("model.zip", "vecnormalize.pkl", "best_model.zip", "best_vecnormalize.pkl",
                 "best.json", "evaluations.npz", "progress.csv", "checkpoints/model_200_steps.zip"):
        assert (out / name).is_file(), name
    return {"out": out, "hp": hp, "argv": argv}


@pytest.fixture()
def run_copy(finished_run: dict[str, Any], tmp_path: Path) -> dict[str, Any]:
    """A private copy of the finished run (tests may change it)."""
    out = tmp_path / "run"
    shutil.copytree(finished_run["out"], out)
    return {**finished_run, "out": out}


# ---------------------------------------------------------------------------------------------
# item 5: a finished run survives failing and second commands
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("bad", [["--eps", "-1"], ["--eps", "nan"], ["--threads", "0"],
                                 ["--checkpoint-freq", "-5"], ["--filter", "qp", "--env", PLANT]])
def test_failing_command_leaves_finished_run_untouched(run_copy: dict[str, Any], bad: list[str],
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = run_copy["out"]
    before = snapshot(out)
    rc, _, err = train([*base_argv(out, run_copy["hp"]), "--timesteps", "300", *bad], capsys)
    assert snapshot(out) == before  # best_model.zip & co. still there, byte-identical
    assert rc == 2
    one_line_error(err, "train.py")


def test_second_run_into_finished_dir_is_refused(run_copy: dict[str, Any],
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = run_copy["out"]
    before = snapshot(out)
    rc, _, err = train([*base_argv(out, run_copy["hp"]), "--timesteps", "100",
                        "--eval-freq", "0"], capsys)
    assert snapshot(out) == before
    assert rc == 2
    line = one_line_error(err, "train.py")
    assert str(out) in line and "--overwrite" in line and "--resume" in line


def test_overwrite_replaces_the_run(run_copy: dict[str, Any],
                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = run_copy["out"]
    (out / "notes.txt").write_text("mine")  # not train.py's: left alone
    old_events = set(out.glob("events.out.tfevents.*"))  # SB3's TensorBoard log, in the root
    assert old_events
    rc, _, _ = train([*base_argv(out, run_copy["hp"]), "--timesteps", "100", "--eval-freq", "0",
                      "--checkpoint-freq", "100", "--overwrite"], capsys)
    assert rc == 0
    # the earlier run's best model, evaluations and checkpoints are gone (stale for evaluate.py)
    for name in ("best_model.zip", "best_vecnormalize.pkl", "best.json", "evaluations.npz",
                 "checkpoints/model_200_steps.zip"):
        assert not (out / name).exists(), name
    assert (out / "notes.txt").read_text() == "mine"
    new_events = set(out.glob("events.out.tfevents.*"))
    assert len(new_events) == 1 and not new_events & old_events
    config = json.loads((out / "config.json").read_text())
    assert config["num_timesteps"] == 100 and config["args"]["overwrite"] is True
    assert evaluate_script.run_files(out, "best")[0] == out / "model.zip"
    rc, _, err = train([*base_argv(out, run_copy["hp"]), "--timesteps", "100", "--overwrite",
                        "--resume"], capsys)
    assert rc == 2 and "--overwrite" in one_line_error(err, "train.py")


# ---------------------------------------------------------------------------------------------
# item 6: --resume
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("change, named", [
    (["--eps", "0.1"], ["--eps 0.1", "0.05"]),
    (["--filter", "none"], ["--filter none", "qp"]),
    (["--algo", "sac"], ["--algo sac", "ppo"]),
    (["--env", ARM], [f"--env {ARM}", TOY]),
    (["--eps-dist", "uniform:0.01:0.02"], ["--eps-dist uniform:0.01:0.02", "None"]),
])
def test_resume_refuses_other_arguments(run_copy: dict[str, Any], change: list[str],
                                        named: list[str],
                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = run_copy["out"]
    before = snapshot(out)
    argv = base_argv(out, run_copy["hp"])
    for flag, value in zip(change[::2], change[1::2]):
        if flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag, value]
    rc, _, err = train([*argv, "--timesteps", "400", "--resume"], capsys)
    assert snapshot(out) == before
    assert rc == 2
    line = one_line_error(err, "train.py")
    for text in named:
        assert text in line, (text, line)
    assert "config.json" in line


def test_resume_refuses_other_hyperparameters(run_copy: dict[str, Any], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = run_copy["out"]
    hp = tmp_path / "other.yaml"
    hp.write_text(yaml.safe_dump({TOY: {**PPO_HP, "gamma": 0.9}}))
    before = snapshot(out)
    rc, _, err = train([*base_argv(out, hp), "--timesteps", "400", "--resume"], capsys)
    assert snapshot(out) == before
    assert rc == 2 and "gamma" in one_line_error(err, "train.py")


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_resume_keeps_earlier_progress_rows(run_copy: dict[str, Any],
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = run_copy["out"]
    old = (out / "progress.csv").read_bytes()
    # (a row per rollout and one per evaluation)
    old_steps = {int(r["time/total_timesteps"]) for r in _rows(out / "progress.csv")}
    assert old_steps == {100, 200, 300}  # the rows at 300 are past the newest checkpoint (200)
    argv = [*base_argv(out, run_copy["hp"]), "--eval-freq", "100", "--eval-episodes", "1",
            "--checkpoint-freq", "200"]
    rc, printed, _ = train([*argv, "--timesteps", "400", "--resume"], capsys)
    assert rc == 0
    assert "resuming from" in printed and "progress.csv.1" in printed
    assert (out / "progress.csv.1").read_bytes() == old  # moved aside whole
    new_steps = {int(r["time/total_timesteps"]) for r in _rows(out / "progress.csv")}
    assert new_steps == {300, 400}  # continued from the checkpoint at 200
    assert json.loads((out / "config.json").read_text())["num_timesteps"] == 400
    # a second resume keeps both earlier files
    rc, _, _ = train([*argv, "--timesteps", "500", "--resume"], capsys)
    assert rc == 0
    assert (out / "progress.csv.1").read_bytes() == old and (out / "progress.csv.2").is_file()


def test_resume_sets_a_torn_newest_checkpoint_aside(run_copy: dict[str, Any],
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """A process killed while SB3 wrote its newest checkpoint (in place) leaves it torn:
    ``--resume`` then says so on stderr, keeps the torn files as ``*.torn`` and continues from
    the checkpoint before it (here a copy at 100 steps)."""
    ckpts = run_copy["out"] / "checkpoints"
    for name in ("model_{}_steps.zip", "model_vecnormalize_{}_steps.pkl"):
        shutil.copy(ckpts / name.format(200), ckpts / name.format(100))
    torn = ckpts / "model_200_steps.zip"
    whole = torn.read_bytes()
    torn.write_bytes(whole[: len(whole) // 2])
    argv = [*base_argv(run_copy["out"], run_copy["hp"]), "--eval-freq", "100",
            "--eval-episodes", "1", "--checkpoint-freq", "200"]
    rc, printed, err = train([*argv, "--timesteps", "400", "--resume"], capsys)
    assert rc == 0, err
    assert f"the newest checkpoint {torn} is torn" in err
    assert f"resuming from {ckpts / 'model_100_steps.zip'}" in printed
    assert (ckpts / "model_200_steps.zip.torn").read_bytes() == whole[: len(whole) // 2]
    assert (ckpts / "model_vecnormalize_200_steps.pkl.torn").is_file()
    assert json.loads((run_copy["out"] / "config.json").read_text())["num_timesteps"] == 400


def test_checkpoint_freq_zero_writes_no_checkpoints(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    hp = write_hp(tmp_path / "hp.yaml")
    out = tmp_path / "run"
    rc, _, _ = train([*base_argv(out, hp), "--timesteps", "200", "--eval-freq", "0",
                      "--checkpoint-freq", "0"], capsys)
    assert rc == 0
    assert (out / "model.zip").is_file()
    assert not list(out.rglob("model_*_steps*"))
    # nothing to resume from: refused (not a silent fresh start over the finished run)
    before = snapshot(out)
    rc, _, err = train([*base_argv(out, hp), "--timesteps", "300", "--resume"], capsys)
    assert snapshot(out) == before
    assert rc == 2 and "no checkpoint" in one_line_error(err, "train.py")


# ---------------------------------------------------------------------------------------------
# item 2: evaluate.py and missing normalisation statistics
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("which, stats", [("best", "best_vecnormalize.pkl"),
                                          ("final", "vecnormalize.pkl")])
def test_evaluate_refuses_missing_statistics(run_copy: dict[str, Any], which: str, stats: str,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = run_copy["out"]
    (out / stats).unlink()
    try:
        rc = evaluate_script.main(["--model", str(out), "--which", which, "--eps-grid", "0.05",
                                   "--episodes", "1", "--no-plot"])
    except Exception as exc:  # noqa: BLE001
        rc = exc
    assert not (out / "eval.csv").exists()  # no evaluation on raw observations
    assert rc == 2
    line = one_line_error(capsys.readouterr().err, "evaluate.py")
    assert stats in line and str(out) in line and "normalize" in line
    with pytest.raises(FileNotFoundError, match=stats):
        evaluate_script.load_run(out, which)


def test_evaluate_script_missing_statistics_exit_status(run_copy: dict[str, Any]) -> None:
    out = run_copy["out"]
    (out / "best_vecnormalize.pkl").unlink()
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train" / "evaluate.py"), "--model", str(out),
         "--eps-grid", "0.05", "--episodes", "1", "--no-plot"],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
        env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert proc.returncode == 2
    line = one_line_error(proc.stderr, "evaluate.py")
    assert "best_vecnormalize.pkl" in line and "--which final" in line


# ---------------------------------------------------------------------------------------------
# item 10: bad input -> one line, exit 2, no traceback
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("bad, expected", [
    (["--env", "ArmMotor-v0"], ["'ArmMotor-v0'", "--env sp_gym/ArmMotor-v0"]),
    (["--eps", "-1"], ["--eps", "-1"]),
    (["--threads", "0"], ["--threads", "0"]),
    (["--env", PLANT, "--filter", "qp"], [PLANT, "--filter none"]),
    (["--algo", "a2c"], ["a2c"]),  # argparse's own error (exit 2 already before)
    (["--timesteps", "-5"], ["--timesteps", "-5"]),
    (["--checkpoint-freq", "-1"], ["--checkpoint-freq", "-1"]),
    (["--hyperparams", "/nonexistent/hp.yaml"], ["/nonexistent/hp.yaml"]),
])
def test_train_script_bad_input_one_line(tmp_path: Path, bad: list[str],
                                         expected: list[str]) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train" / "train.py"), "--out", str(out), *FAST, *bad],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
        env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("train.py: error: ")
    if bad[0] != "--algo":
        assert proc.stderr.strip() == last  # one line, no usage dump
    for text in expected:
        assert text in last, (text, last)
    assert not out.exists()  # rejected before anything is written


def test_evaluate_script_bad_input_one_line(tmp_path: Path) -> None:
    for argv, expected in ((["--model", str(tmp_path / "nope")], "not a finished run"),
                           (["--model", str(tmp_path), "--episodes", "0"], "--episodes"),
                           (["--model", str(tmp_path), "--eps-grid", "1:2"], "eps grid")):
        proc = subprocess.run(
            [sys.executable, str(ROOT / "train" / "evaluate.py"), *argv, "--no-plot"],
            capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert expected in one_line_error(proc.stderr, "evaluate.py")


def test_corrupt_config_is_a_one_line_error(run_copy: dict[str, Any],
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = run_copy["out"]
    (out / "config.json").write_text('{"args": ')  # e.g. a truncated copy
    before = snapshot(out)
    rc, _, err = train([*base_argv(out, run_copy["hp"]), "--timesteps", "400", "--resume"],
                       capsys)
    assert snapshot(out) == before
    assert rc == 2 and "config.json is not valid JSON" in one_line_error(err, "train.py")
    rc = evaluate_script.main(["--model", str(out), "--eps-grid", "0.05", "--episodes", "1",
                               "--no-plot"])
    assert rc == 2
    assert "config.json is not valid JSON" in one_line_error(capsys.readouterr().err,
                                                             "evaluate.py")
