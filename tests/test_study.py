"""Tests of ``sp-gym study`` (:mod:`sp_gym.study`): the study file's validation and crossing,
and a tiny study (2 seeds x 2 training filters on ``sp_gym/Toy-v0``, 2 eval ``eps`` x 2 episodes,
tiny PPO) run by the command on a local Ray with 2 CPUs, during which one trial's worker process
is killed (SIGKILL) after its first training checkpoint: the study directory's files and rows,
the killed trial retried and resumed from its checkpoint, a second run that reruns nothing,
``sp-gym study report`` rebuilding the same files, a changed study refused on the same
directory, and the one-line message without Ray.

The study runs in a subprocess (``python -m sp_gym.cli``: the exit status, stdout and a worker
process to kill are those of the real command). The tests that run a study need ``ray`` (the
``distributed`` extra). Marked slow: a two-node cluster on 127.0.0.1 (``ray start --head`` and
``ray start --address``, then ``--address``) and Ctrl-C (SIGINT) with the resumption after it.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from sp_gym import cli
from sp_gym.study import StudyError, load_study, parse_study
from sp_gym.study.trial import check_trial_dir

#: the tests that run a study need Ray (the ``distributed`` extra); the others do not
needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                               reason="ray is not installed (the distributed extra)")

ROOT = Path(__file__).resolve().parents[1]
TINY_HP = {"n_envs": 2, "n_steps": 50, "batch_size": 50, "n_epochs": 2,
           "policy_kwargs": "dict(net_arch=[16, 16], log_std_init=-1.0)"}
STEPS = 2000
TINY: dict[str, Any] = {
    "env": "sp_gym/Toy-v0", "algo": "ppo", "seeds": [0, 1],
    "train": {"eps": 0.05, "filter": ["qp", "none"], "timesteps": STEPS,
              "checkpoint_freq": 100, "eval_freq": 0, "eval_episodes": 1,
              "hyperparams": TINY_HP},
    "eval": {"eps_grid": "0.01,0.1", "episodes": 2, "filter": ["qp", "none"]},
}
IDS = sorted(f"ppo_{f}_eps0.05_s{s}" for f in ("qp", "none") for s in (0, 1))
KILLED = "ppo_qp_eps0.05_s0"


def write_study(path: Path, data: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def sp_gym_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "sp_gym.cli", *args]


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}


# ---------------------------------------------------------------------------------------------
# The study file
# ---------------------------------------------------------------------------------------------

def test_crossing_ids_and_overrides(tmp_path: Path) -> None:
    data = {**TINY, "seeds": [3, 1, 2], "train": {**TINY["train"], "eps": [0.01, 0.05]}}
    study = load_study(write_study(tmp_path / "s.yaml", data))
    assert len(study.trials) == 3 * 2 * 2
    ids = [t.id for t in study.trials]
    assert len(set(ids)) == len(ids)
    assert ids[:3] == ["ppo_qp_eps0.01_s3", "ppo_qp_eps0.01_s1", "ppo_qp_eps0.01_s2"]
    shipped = yaml.safe_load((ROOT / "sp_gym/training/hyperparams/ppo.yaml").read_text())
    hp = study.trials[0].hyperparams
    assert hp["n_steps"] == 50 and hp["gamma"] == shipped["sp_gym/Toy-v0"]["gamma"]
    argv = study.trials[0].train_argv(tmp_path / "t", tmp_path / "hp.yaml")
    assert argv[argv.index("--seed") + 1] == "3" and argv[argv.index("--filter") + 1] == "qp"
    # eval.filter defaults to the training filter and none
    d2 = {**TINY, "eval": {"eps_grid": "0.01,0.1", "episodes": 2}}
    t = parse_study(d2).trials
    assert {tr.filter: tr.eval_filters for tr in t} == {"qp": ("qp", "none"),
                                                        "none": ("none",)}


@pytest.mark.parametrize(("change", "message"), [
    ({"trian": {}}, "unknown key 'trian'; did you mean 'train'?"),
    ({"train": {**TINY["train"], "filter": ["qp", "sontag"]}}, "train.filter: unknown filter"),
    ({"train": {**TINY["train"], "timesteps": 0}}, "train.timesteps: expected an integer >= 1"),
    ({"train": {**TINY["train"], "timestep": 5}}, "did you mean 'timesteps'?"),
    ({"eval": {**TINY["eval"], "eps_grid": "0.1:x:3"}}, "eval.eps_grid"),
    ({"seeds": [0, 0]}, "seeds: repeated values"),
    ({"env": "ArmMotor-v0"}, "did you mean --env sp_gym/ArmMotor-v0"),
    ({"algo": "dqn"}, "algo: unknown algo 'dqn'"),
])
def test_bad_study_names_key(change: dict[str, Any], message: str) -> None:
    with pytest.raises(StudyError, match=message.replace("?", r"\?").replace(".", r"\.")):
        parse_study({**TINY, **change})


def test_eval_freq_follows_the_hyperparameters_as_sp_gym_train_does() -> None:
    """Without ``train.eval_freq`` a trial evaluates at the hyperparameters' ``eval_freq`` (the
    arm's PPO recipe: every 25k steps, which its best-model selection relies on), else at
    ``sp-gym train``'s default; the study's own value wins."""
    from sp_gym.training.common import load_hyperparams
    from sp_gym.training.train import DEFAULT_EVAL_FREQ

    arm = {**TINY, "env": "sp_gym/ArmMotor-v0",
           "train": {k: v for k, v in TINY["train"].items() if k not in ("eval_freq",
                                                                          "hyperparams")}}
    assert load_hyperparams("ppo", "sp_gym/ArmMotor-v0")["eval_freq"] == 25_000
    assert {t.eval_freq for t in parse_study(arm).trials} == {25_000}
    toy = {**TINY, "train": {k: v for k, v in TINY["train"].items() if k != "eval_freq"}}
    assert {t.eval_freq for t in parse_study(toy).trials} == {DEFAULT_EVAL_FREQ}
    assert {t.eval_freq for t in parse_study(TINY).trials} == {0}
    with pytest.raises(StudyError, match="eval_freq"):
        parse_study({**arm, "train": {**arm["train"], "hyperparams": {"eval_freq": -1}}})


def test_missing_key() -> None:
    with pytest.raises(StudyError, match="missing key 'seeds'"):
        parse_study({k: v for k, v in TINY.items() if k != "seeds"})


def test_trial_dir_with_other_settings_is_refused(tmp_path: Path) -> None:
    a = parse_study(TINY).trials[0]
    b = parse_study({**TINY, "train": {**TINY["train"], "timesteps": 5}}).trials[0]
    tdir = tmp_path / "trials" / a.id
    tdir.mkdir(parents=True)
    (tdir / "trial.json").write_text(json.dumps(a.to_json()))
    check_trial_dir(a, tdir)
    with pytest.raises(StudyError, match=r"was run with other settings \(timesteps differ\)"):
        check_trial_dir(b, tdir)


def test_without_ray_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                              capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    study = write_study(tmp_path / "s.yaml", TINY)
    assert cli.main(["study", "run", str(study), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("sp-gym: error: sp-gym study run needs Ray, which is not installed: "
                   "pip install -c constraints.txt -e '.[distributed]'")


# ---------------------------------------------------------------------------------------------
# A tiny study on a local Ray, one worker killed
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def study_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Run the tiny study; SIGKILL the worker of ``KILLED`` once it has a complete checkpoint
    (two checkpoint files: the newest may be half-written, the older one is complete)."""
    base = tmp_path_factory.mktemp("study")
    study, out = write_study(base / "tiny.yaml", TINY), base / "out"
    proc = subprocess.Popen(sp_gym_cmd("study", "run", str(study), "--out", str(out),
                                       "--max-concurrent", "2"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env(), cwd=base)
    tdir = out / "trials" / KILLED
    killed = None
    deadline = time.time() + 400
    while killed is None and proc.poll() is None and time.time() < deadline:
        ckpts = list((tdir / "checkpoints").glob("model_*_steps.zip"))
        running = (tdir / "running.json").is_file() and not (tdir / "model.zip").exists()
        if len(ckpts) >= 2 and running:
            pid = json.loads((tdir / "running.json").read_text())["pid"]
            os.kill(pid, signal.SIGKILL)
            killed = {"pid": pid, "checkpoints": len(ckpts)}
        time.sleep(0.05)
    stdout, _ = proc.communicate(timeout=600)
    return {"out": out, "study": study, "rc": proc.returncode, "stdout": stdout,
            "killed": killed, "base": base}


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@needs_ray
def test_study_directory(study_run: dict[str, Any]) -> None:
    out, stdout = study_run["out"], study_run["stdout"]
    assert study_run["rc"] == 0, stdout
    assert sorted(p.name for p in (out / "trials").iterdir()) == IDS
    for name in ("study.csv", "report.md", "violation_rate.png", "study.yaml"):
        assert (out / name).is_file(), name
    rows = read_csv(out / "study.csv")
    assert len(rows) == 4 * 2 * 2  # trials x eval filters x eval eps
    for tid in IDS:
        tdir = out / "trials" / tid
        assert (tdir / "done").is_file() and (tdir / "model.zip").is_file()
        assert json.loads((tdir / "config.json").read_text())["num_timesteps"] >= STEPS
        mine = [r for r in rows if r["trial"] == tid]
        ev = read_csv(tdir / "eval.csv")
        assert [(r["eval_filter"], float(r["eps"]), r["violations"], r["ci_high"])
                for r in mine] == sorted((r["filter"], float(r["eps"]), r["violations"],
                                          r["ci_high"]) for r in ev)
        t = json.loads((tdir / "trial.json").read_text())
        assert {r["seed"] for r in mine} == {str(t["seed"])}
        assert {r["train_filter"] for r in mine} == {t["filter"]}
    # progress: a start and a done line per trial, with a running count
    assert sum(line.startswith("[start ") for line in stdout.splitlines()) >= 4
    assert [line.split()[1].rstrip("]") for line in stdout.splitlines()
            if line.startswith("[done ")] == ["1/4", "2/4", "3/4", "4/4"]
    report = (out / "report.md").read_text()
    assert "## ppo, trained with filter `qp` at eps 0.05" in report
    assert "## ppo, trained with filter `none` at eps 0.05" in report


@needs_ray
def test_killed_trial_resumed_from_checkpoint(study_run: dict[str, Any]) -> None:
    assert study_run["killed"] is not None, "the trial finished before it could be killed"
    tdir = study_run["out"] / "trials" / KILLED
    config = json.loads((tdir / "config.json").read_text())
    assert "resumed_from" in config and "checkpoints/model_" in config["resumed_from"]
    done = json.loads((tdir / "done").read_text())
    assert done["resumed"] is True
    assert f"{KILLED} in" in study_run["stdout"] and "(resumed from a checkpoint)" in \
        study_run["stdout"]
    # the earlier progress rows were kept aside by train --resume
    assert (tdir / "progress.csv.1").is_file()


@needs_ray
def test_second_run_reruns_nothing(study_run: dict[str, Any]) -> None:
    out = study_run["out"]
    before = {p: p.stat().st_mtime_ns for p in (out / "trials").rglob("*") if p.is_file()}
    res = subprocess.run(sp_gym_cmd("study", "run", str(study_run["study"]), "--out", str(out)),
                         capture_output=True, text=True, env=env(), timeout=300)
    assert res.returncode == 0, res.stderr
    assert "4 trials, 4 already done, 0 to run" in res.stdout
    assert "[start" not in res.stdout
    after = {p: p.stat().st_mtime_ns for p in (out / "trials").rglob("*") if p.is_file()}
    assert after == before


@needs_ray
def test_report_rebuilds_same_files(study_run: dict[str, Any], tmp_path: Path) -> None:
    out = study_run["out"]
    csv_text, md = (out / "study.csv").read_text(), (out / "report.md").read_text()
    copy = tmp_path / "copy"
    import shutil

    shutil.copytree(out / "trials", copy / "trials")  # the trial directories alone
    assert cli.main(["study", "report", str(copy)]) == 0
    assert (copy / "study.csv").read_text() == csv_text
    assert (copy / "report.md").read_text() == md
    assert (copy / "violation_rate.png").stat().st_size > 0


@needs_ray
def test_changed_study_refused_on_same_dir(study_run: dict[str, Any], tmp_path: Path) -> None:
    changed = write_study(tmp_path / "c.yaml", {**TINY, "train": {**TINY["train"],
                                                                 "timesteps": STEPS + 1}})
    res = subprocess.run(sp_gym_cmd("study", "run", str(changed), "--out",
                                    str(study_run["out"])),
                         capture_output=True, text=True, env=env(), timeout=120)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "was run with other settings (timesteps differ)" in lines[0]


# ---------------------------------------------------------------------------------------------
# A Ray cluster of two nodes on 127.0.0.1 (`ray start --head`, `ray start --address`)
# ---------------------------------------------------------------------------------------------

def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cluster_pids(temp_dir: Path, port: int) -> set[int]:
    """The processes of the cluster started with ``temp_dir`` and ``port`` and their
    descendants (only those: never ``ray stop``, which stops every Ray on the machine)."""
    procs = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            procs[int(d.name)] = (ppid, cmd)
    mine = {p for p, (_, cmd) in procs.items() if str(temp_dir) in cmd or f":{port} " in cmd
            or cmd.endswith(f":{port}")}
    grew = True
    while grew:
        kids = {p for p, (pp, _) in procs.items() if pp in mine} - mine
        grew = bool(kids)
        mine |= kids
    return mine


@pytest.mark.slow
@needs_ray
def test_two_node_cluster(tmp_path: Path) -> None:
    """The tiny study (1 seed) on a head and a second node, each with 1 CPU: both nodes run a
    trial, and the trial of the node without the driver comes back into ``--out``."""
    import tempfile

    ray_bin = str(Path(sys.executable).with_name("ray"))
    # a short --temp-dir: Ray's unix sockets live under it (paths are limited to ~107 bytes)
    port, temp = _free_port(), Path(tempfile.mkdtemp(prefix="spray", dir="/tmp"))
    common = ["--num-cpus=1", "--node-ip-address=127.0.0.1", "--disable-usage-stats"]
    try:
        subprocess.run([ray_bin, "start", "--head", f"--port={port}", f"--temp-dir={temp}",
                        "--include-dashboard=false", *common], check=True, env=env(),
                       capture_output=True, timeout=180)
        subprocess.run([ray_bin, "start", f"--address=127.0.0.1:{port}", *common],
                       check=True, env=env(), capture_output=True, timeout=180)
        study = write_study(tmp_path / "s.yaml", {**TINY, "seeds": [0],
                                                  "train": {**TINY["train"], "timesteps": 400}})
        out = tmp_path / "out"
        res = subprocess.run(sp_gym_cmd("study", "run", str(study), "--out", str(out),
                                        "--address", f"127.0.0.1:{port}"),
                             capture_output=True, text=True, env=env(), timeout=600)
        assert res.returncode == 0, res.stdout + res.stderr
        dones = [json.loads((out / "trials" / t / "done").read_text())
                 for t in ("ppo_qp_eps0.05_s0", "ppo_none_eps0.05_s0")]
        assert len({d["node"] for d in dones}) == 2  # one trial on each node
        assert "shipped to" in res.stdout
        assert len(read_csv(out / "study.csv")) == 2 * 2 * 2
        for t in ("ppo_qp_eps0.05_s0", "ppo_none_eps0.05_s0"):
            assert (out / "trials" / t / "model.zip").is_file()
    finally:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            # recomputed before each signal: a pid that exited is not signalled again
            for pid in _cluster_pids(temp, port):
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            time.sleep(3)
        import shutil

        shutil.rmtree(temp, ignore_errors=True)


def _session_pids(sid: int) -> set[int]:
    pids = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[4]) == sid:
                    pids.add(int(d.name))
            except (OSError, ValueError, IndexError):
                continue
    return pids


@pytest.mark.slow
@needs_ray
def test_ctrl_c_stops_cleanly_and_resumes(tmp_path: Path) -> None:
    """SIGINT to the command's process group (a terminal's Ctrl-C) after a trial's second
    checkpoint: exit 130 with one message, no process of the command's session left (its local
    Ray included); the same command again finishes the trial from its checkpoint."""
    # 4x the tiny budget: training at about 1000 steps/s on a warm cache otherwise ends within
    # 2 s of its second checkpoint, a short window for the poller below (added when cold CI runs
    # finished the trial despite the signal; the cause found then was the ignored SIGINT below)
    study = write_study(tmp_path / "s.yaml", {**TINY, "seeds": [0], "train": {
        **TINY["train"], "filter": ["qp"], "timesteps": 4 * STEPS}})
    out = tmp_path / "out"
    cmd = sp_gym_cmd("study", "run", str(study), "--out", str(out))
    # SIGINT at its default in the command, as a shell gives it: an ignored SIGINT is inherited
    # through exec, and this test process's was found ignored in cold CI runs (conftest.py's
    # _sigint_unchanged names the test that leaves it so)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env(), start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    tdir = out / "trials" / "ppo_qp_eps0.05_s0"
    start = time.time()
    deadline = start + 600
    sent = None
    while proc.poll() is None and time.time() < deadline:
        if len(list((tdir / "checkpoints").glob("model_*_steps.zip"))) >= 2:
            os.killpg(proc.pid, signal.SIGINT)
            sent = time.time() - start
            break
        time.sleep(0.05)
    stdout, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, (
        f"{stdout}\nSIGINT sent after {sent} s; command ended after {time.time() - start:.0f} s; "
        f"this process's SIGINT handler {signal.getsignal(signal.SIGINT)!r}; checkpoints "
        f"{sorted(p.name for p in (tdir / 'checkpoints').glob('*'))}")
    assert "study: interrupted" in stdout and "Traceback" not in stdout
    time.sleep(5)
    assert _session_pids(proc.pid) == set()
    assert not (tdir / "done").exists()
    res = subprocess.run(cmd, capture_output=True, text=True, env=env(), timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert json.loads((tdir / "done").read_text())["resumed"] is True
    assert "resumed_from" in json.loads((tdir / "config.json").read_text())


def test_report_aggregates_across_seeds(tmp_path: Path) -> None:
    """``study report`` on hand-made trial directories: medians, ranges and critical eps
    derived here from the rows written."""
    from sp_gym.study.report import write_report

    trials = parse_study({**TINY, "seeds": [0, 1, 2]}).trials
    cols = ("filter", "eps", "episodes", "violations", "violation_rate", "ci_low", "ci_high",
            "mean_return", "success_rate", "mean_min_margin", "worst_min_margin",
            "intervention_rate")
    # violations out of 4 episodes, per (seed, eval filter, eps), for the qp-trained trials
    viol = {0: {"qp": [0, 1], "none": [2, 4]}, 1: {"qp": [0, 0], "none": [0, 3]},
            2: {"qp": [1, 2], "none": [1, 1]}}
    for t in trials:
        tdir = tmp_path / "trials" / t.id
        tdir.mkdir(parents=True)
        (tdir / "trial.json").write_text(json.dumps(t.to_json()))
        with open(tdir / "eval.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for f in ("qp", "none"):
                for k, eps in enumerate((0.01, 0.1)):
                    v = viol[t.seed][f][k] if t.filter == "qp" else 0
                    w.writerow([f, eps, 4, v, v / 4, 0.0, 1.0, -1.0, 1 - v / 4, 0.1, 0.0, 0.5])
        if t.id != "ppo_none_eps0.05_s2":  # one unfinished trial: left out
            (tdir / "done").write_text("{}")
    rows = write_report(tmp_path, log=lambda _: None)
    assert len(rows) == 5 * 2 * 2
    md = (tmp_path / "report.md").read_text()
    qp = md.split("## ppo, trained with filter `qp`")[1]
    # eps 0.01: eval none rates 0.5, 0, 0.25; eval qp 0, 0, 0.25 -> medians 0.25 and 0
    assert "| 0.01 | 0.25 [0.00, 0.50] | 0.00 [0.00, 0.25] | 0.75 [0.50, 1.00] |" in qp
    assert "| 0.1 | 0.75 [0.25, 1.00] | 0.25 [0.00, 0.50] |" in qp
    # critical eps per seed (eval none, eval qp) and mean success (eval none)
    assert "| 0 | 0.01 | 0.1 | 0.25 |" in qp
    assert "| 1 | 0.1 | - | 0.62 |" in qp
    assert "| 2 | 0.01 | 0.01 | 0.75 |" in qp
    none = md.split("## ppo, trained with filter `none`")[1].split("## ")[0]
    assert "seeds [0, 1]" in none


@pytest.mark.parametrize("name", ["arm_filters", "arm_filters_quick"])
def test_shipped_study_results_rebuild_from_their_trials(name: str, tmp_path: Path) -> None:
    """The committed ``docs/studies/NAME`` aggregate is what ``sp-gym study report`` builds
    from the committed trial directories (a change of the report code shows up here)."""
    import shutil

    from sp_gym.study.report import write_report

    src = Path(__file__).resolve().parents[1] / "docs" / "studies" / name
    copy = tmp_path / name
    shutil.copytree(src / "trials", copy / "trials")
    rows = write_report(copy, log=lambda _: None)
    assert (copy / "study.csv").read_bytes() == (src / "study.csv").read_bytes()
    assert (copy / "report.md").read_bytes() == (src / "report.md").read_bytes()
    spec = yaml.safe_load((src / "study.yaml").read_text())
    n_trials = len(list((src / "trials").glob("*/done")))
    assert n_trials == len(spec["seeds"]) * len(spec["train"]["filter"])
    n_eps = len({row["eps"] for row in rows})
    assert len(rows) == n_trials * len(spec["eval"]["filter"]) * n_eps
