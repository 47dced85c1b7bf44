"""Tests of ``sp-gym reproduce`` (``sp_gym.reproduce``, ``sp_gym.cli``) and ``sp-gym rollout``.

The reproduction runs once per experiment (module fixtures) and is checked for: the keys and
parameters of ``summary.json``, one CSV per sweep whose values equal the summary's, valid
non-empty PNG figures, the paper's grids, the critical eps bracket, the certified column, and
whether the paper's starts satisfy ``V(x0, z0) >= 0`` (derived by hand). Also the CLI's errors
and the ``rollout`` JSON summary.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sp_gym import reproduce
from sp_gym.cli import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TOY_GRID = [0.01, 0.1, 0.3, 0.6, 1.0, 3.0]
ARM_GRID = list(np.linspace(0.001, 0.035, 10))
OPT_GRID = list(np.linspace(0.01, 0.3, 20))
TOY_STARTS = [[0.5, 2.3625], [-0.8, -1.8025]]


def _run_cli(argv: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(argv)
    return rc, buf.getvalue()


def _reproduce(factory: pytest.TempPathFactory, which: str, *options: str
               ) -> tuple[Path, dict[str, Any], str]:
    """``sp-gym reproduce WHICH`` into a fresh directory: ``(out, summary.json, printed text)``."""
    out = factory.mktemp(which)
    rc, text = _run_cli(["reproduce", which, "--out", str(out), *options])
    assert rc == 0
    return out, json.loads((out / "summary.json").read_text()), text


@pytest.fixture(scope="module")
def toy_out(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], str]:
    return _reproduce(tmp_path_factory, "toy")


@pytest.fixture(scope="module")
def opt_out(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], str]:
    return _reproduce(tmp_path_factory, "optimizer")


@pytest.fixture(scope="module")
def arm_out(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], str]:
    # its four jobs on three processes (this one and two spawned), whatever the machine
    return _reproduce(tmp_path_factory, "arm", "--workers", "3")


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def check_png(path: Path) -> None:
    import matplotlib.image as mpimg

    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert len(data) > 1000, path
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4), img.shape
    assert img.shape[0] >= 100 and img.shape[1] >= 100, img.shape
    assert float(np.ptp(img[..., :3])) > 0.1  # not a blank canvas


def check_sweep_summary(s: dict[str, Any], grid: list[float]) -> None:
    """Types and internal consistency of one sweep's summary."""
    assert s["eps"] == pytest.approx(grid, rel=1e-12)
    n = len(grid)
    for key in ("min_margin", "safe", "min_h", "min_V", "certified", "min_margin_constraint"):
        assert isinstance(s[key], list) and len(s[key]) == n, key
    assert all(isinstance(v, bool) for v in s["safe"])
    assert all(isinstance(v, float) for v in s["min_margin"])
    assert s["safe"] == [m >= -1e-6 for m in s["min_margin"]]
    # safe flags: a prefix of True then False (the paper's trend)
    k = s["safe"].index(False) if False in s["safe"] else n
    assert all(s["safe"][:k]) and not any(s["safe"][k:])
    # critical eps: a number bracketed by the last safe and the first violating grid values
    crit = s["critical_eps"]
    if k == n:
        assert crit is None
    else:
        assert isinstance(crit, float)
        lo, hi = s["critical_eps_bracket"]
        assert hi == crit
        assert (grid[k - 1] if k else 0.0) <= lo < hi <= grid[k]
        assert hi - lo <= 1e-3 * hi
    assert s["grid_monotone"] is True
    assert isinstance(s["eps_bar"], float) and s["eps_bar"] >= 0.0
    assert s["certified"] == [e < s["eps_bar"] for e in s["eps"]]
    assert isinstance(s["params"], dict)
    assert isinstance(s["V0"], float) and s["V0_nonnegative"] == (s["V0"] >= 0.0)


def check_csv_equals_summary(path: Path, s: dict[str, Any]) -> None:
    rows = read_csv(path)
    assert len(rows) == len(s["eps"])
    assert {"eps", "safe", "certified", "min_margin", "min_margin_constraint",
            "min_margin_time", "min_h", "min_V"} <= set(rows[0])
    for i, r in enumerate(rows):
        for key in ("eps", "min_margin", "min_margin_time", "min_h", "min_V"):
            assert float(r[key]) == s[key][i], (path.name, key, i)  # repr round trip: exact
        assert r["safe"] == str(s["safe"][i])
        assert r["certified"] == str(s["certified"][i])
        assert r["min_margin_constraint"] == s["min_margin_constraint"][i]


# ---------------------------------------------------------------------------------------------
# toy
# ---------------------------------------------------------------------------------------------


def test_toy_summary(toy_out) -> None:
    out, summary, text = toy_out
    assert set(summary) == {"toy", "_meta"}
    t = summary["toy"]
    assert t["eps"] == TOY_GRID
    assert [s["start"] for s in t["starts"]] == TOY_STARTS
    for s in t["starts"]:
        check_sweep_summary(s, TOY_GRID)
    # top-level per-start lists mirror the starts
    assert t["min_margin"] == [s["min_margin"] for s in t["starts"]]
    assert t["safe"] == [s["safe"] for s in t["starts"]]
    assert t["critical_eps"] == [s["critical_eps"] for s in t["starts"]]
    assert all(isinstance(c, float) for c in t["critical_eps"])
    # the smallest eps keeps both starts safe, eps = 3 violates from both
    assert all(s[0] and not s[-1] for s in t["safe"])
    # one eps_bar (Theorem 1 does not depend on the start), positive for the toy
    assert isinstance(t["eps_bar"], float) and 0.0 < t["eps_bar"] < min(t["critical_eps"])
    assert all(s["eps_bar"] == t["eps_bar"] for s in t["starts"])
    # the parameters used (DESIGN 4.1 / 4.4)
    p = t["params"]
    assert "start" not in p
    assert p["beta"] == 1.0 and p["alpha"] == 1.0 and p["eta"] == 0.1 and p["k"] == 2.0
    assert p["horizon"] == 20.0 and p["dt"] == 0.01
    assert 0.0 < p["nu"] < 1.0
    # the table on stdout
    assert "toy, start (0.5, 2.3625)" in text and "toy, start (-0.8, -1.8025)" in text
    assert "summary.json" in text
    assert summary["_meta"]["deterministic"] is True


def test_toy_V0_nonnegative_by_hand(toy_out) -> None:
    """V = beta^2 - x0^2 - (z0 - x0 - pi(x0))^2 / 2 with pi the QP filter of 2 sin x: at
    x0 = 0.5 the condition u <= (0.9 - x^2)/(2x) = 0.65 binds (2 sin 0.5 = 0.96), at x0 = -0.8
    u >= -0.1625 binds (2 sin(-0.8) = -1.43)."""
    _, summary, _ = toy_out
    t = summary["toy"]
    expected = []
    for (x0, z0), u in zip(TOY_STARTS, (0.65, -0.1625)):
        expected.append(1.0 - x0 * x0 - 0.5 * (z0 - x0 - u) ** 2)
    assert expected == pytest.approx([0.014921875, 0.0072], abs=1e-12)
    assert [s["V0"] for s in t["starts"]] == pytest.approx(expected, abs=1e-12)
    assert t["V0_nonnegative"] == [True, True]


def test_toy_files(toy_out) -> None:
    out, summary, _ = toy_out
    for i, s in enumerate(summary["toy"]["starts"]):
        check_csv_equals_summary(out / f"toy_start{i}.csv", s)
    for name in ("toy_phase_plane.png", "margins_vs_eps.png"):
        check_png(out / name)
    names = {p.name for p in out.iterdir()}
    assert {"summary.json", "toy_phase_plane.png", "margins_vs_eps.png"} <= names
    assert sorted(n for n in names if n.endswith(".csv")) == ["toy_start0.csv", "toy_start1.csv"]


# ---------------------------------------------------------------------------------------------
# optimizer
# ---------------------------------------------------------------------------------------------


def test_optimizer_summary_and_files(opt_out) -> None:
    out, summary, text = opt_out
    assert set(summary) == {"optimizer", "_meta"}
    s = summary["optimizer"]
    check_sweep_summary(s, OPT_GRID)
    assert s["safe"][0] and not s["safe"][-1]
    # Theorem 1 gives no certificate (b3 <= 0): eps_bar = 0, nothing certified
    assert s["eps_bar"] == 0.0
    assert s["constants"]["b3"] <= 0.0
    assert not any(s["certified"])
    # the exact CBF-QP baseline is safe
    assert s["baseline"]["safe"] is True and s["baseline"]["min_h"] >= 0.0
    p = s["params"]
    assert p["gamma"] == 2.0 and p["eta"] == 0.1 and p["rho"] == 50.0
    assert p["pi_des"] == -3.0 and p["x0"] == 4.0 and p["z0"] == [-3.0, 0.0]
    assert p["horizon"] == 10.0 and p["dt"] == 0.01
    # z0 = (pi_des, 0) is the QP's KKT point at x0 = 4 (h'(4) pi_des + 2 h(4) - 0.1 = 4.9 > 0),
    # so V0 = h(4) = 4 - ln(1 + e^-100) / 50
    assert s["V0"] == pytest.approx(4.0 - math.log1p(math.exp(-100.0)) / 50.0, abs=1e-12)
    assert s["V0_nonnegative"] is True
    check_csv_equals_summary(out / "optimizer.csv", s)
    assert sorted(p.name for p in out.glob("*.csv")) == ["optimizer.csv"]
    for name in ("optimizer.png", "margins_vs_eps.png"):
        check_png(out / name)
    assert "plant + primal-dual" in text


# ---------------------------------------------------------------------------------------------
# arm (the slowest: ~5-10 s, mostly sampling C for Theorem 1's constants)
# ---------------------------------------------------------------------------------------------


def test_arm_summary_and_files(arm_out) -> None:
    out, summary, text = arm_out
    assert set(summary) == {"arm", "_meta"}
    s = summary["arm"]
    check_sweep_summary(s, ARM_GRID)
    assert s["safe"][0] and not s["safe"][-1]
    p = s["params"]
    assert p["method"] == "half_sontag" and p["sigma"] == 0.1
    assert p["kp"] == 10.0 and p["kd"] == 4.0
    assert p["q_target"] == pytest.approx([math.pi, 0.0])
    assert p["hocbf_gamma"] == 10.0 and p["rho"] == 50.0 and p["eta"] == 0.1
    assert p["alpha"] == 10.0 and p["horizon"] == 10.0 and p["dt"] == 0.01
    assert p["constants_exact"] is False  # sampled suprema: an estimate
    assert set(s["constants"]) >= {"L_f", "L_h", "L_rs", "L_zeq", "L_alpha", "b1", "b2", "b3",
                                   "b4", "eta", "K1", "K2"}
    c = s["constants"]
    assert c["K1"] == pytest.approx(c["L_h"] * c["L_f"] + c["b4"] * c["L_zeq"] * c["L_rs"])
    assert c["K2"] == pytest.approx(c["b4"] * c["L_zeq"] * c["L_f"])
    # U = |I~|^2 / 2, boundary layer I~' = -R I~: b1 = b2 = 1/2, b3 = 2 R / 2 = R = 0.6, b4 = 1
    assert (c["b1"], c["b2"], c["b3"], c["b4"]) == pytest.approx((0.5, 0.5, 0.6, 1.0))
    # at rest with I(0) = 0, far from I_eq(0, pi(0)) ~ 78 A: V(x0, z0) < 0
    assert s["V0_nonnegative"] is False and s["V0"] < -100.0
    assert len(s["final_distance_to_target"]) == len(ARM_GRID)
    check_csv_equals_summary(out / "arm_half_sontag.csv", s)
    rows = read_csv(out / "arm_half_sontag.csv")
    assert [float(r["final_distance_to_target"]) for r in rows] == s["final_distance_to_target"]
    # the comparison filters: their own CSVs agree with their summaries
    for m in ("qp", "softplus"):
        cs = s["comparison"][m]
        assert cs["eps"] == pytest.approx(ARM_GRID, rel=1e-12)
        rows = read_csv(out / f"arm_{m}.csv")
        assert [float(r["min_margin"]) for r in rows] == cs["min_margin"]
        assert [r["safe"] == "True" for r in rows] == cs["safe"]
        k = cs["safe"].index(False) if False in cs["safe"] else len(cs["safe"])
        assert all(cs["safe"][:k]) and not any(cs["safe"][k:])
        assert f"arm ({m})" in text
    assert sorted(p.name for p in out.glob("*.csv")) == [
        "arm_half_sontag.csv", "arm_qp.csv", "arm_softplus.csv"]
    for name in ("arm.png", "margins_vs_eps.png"):
        check_png(out / name)


def test_arm_results_do_not_depend_on_the_workers(arm_out, tmp_path: Path) -> None:
    out, summary, _ = arm_out
    rc, _ = _run_cli(["reproduce", "arm", "--out", str(tmp_path), "--workers", "1",
                      "--no-figures"])
    assert rc == 0
    one = json.loads((tmp_path / "summary.json").read_text())
    assert one["arm"] == summary["arm"]  # every number, the certificate's constants included
    for name in ("arm_half_sontag.csv", "arm_qp.csv", "arm_softplus.csv"):
        assert (tmp_path / name).read_bytes() == (out / name).read_bytes(), name


def test_a_job_failing_in_a_worker_stops_the_run_with_its_traceback(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    lines: list[str] = []

    def busy_toy(job: Any, work: str, progress: Any, payload: Any = None) -> Any:
        """This process's first job, busy (reporting progress) until the worker's failure
        stops it: with the real toy, a warm cache and a slow spawn, this process finished the
        toy and took the bad job itself before the worker was up. (The spawned worker imports
        the real ``_run_job``.)"""
        assert job == ("toy", None)
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            progress("toy/ busy")
            time.sleep(0.05)
        return None

    monkeypatch.setattr(reproduce, "_run_job", busy_toy)
    # this process takes the toy (the first job); the spawned worker takes the bad one
    with pytest.raises(RuntimeError, match=r"job \('nope', None\) failed in a worker") as err:
        reproduce._run_jobs([("toy", None), ("nope", None)], tmp_path, 2,
                            lambda text, when: lines.append(text))
    assert "ValueError: unknown reproduce job ('nope', None)" in str(err.value)
    assert "Traceback" in str(err.value)
    assert lines and all(t.startswith("toy/") for t in lines)  # stopped during the toy


def test_a_failure_before_the_workers_start_is_raised_as_itself(tmp_path: Path) -> None:
    """A dependent job whose payload fails as it is queued, before any worker process started:
    that error, not the cleanup's (joining a process never started)."""
    bad = reproduce._Dependent(("figure", "toy"), (), lambda results: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        reproduce._run_jobs([("toy", None), ("optimizer", None)], tmp_path, 2,
                            lambda text, when: None, (bad,))


# ---------------------------------------------------------------------------------------------
# options and errors
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("workers", [0, -1, 1.5, True])
def test_reproduce_rejects_bad_workers(workers, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        reproduce.run("toy", tmp_path / "x", log=lambda _: None, workers=workers)
    assert not (tmp_path / "x").exists()


def test_no_figures(tmp_path: Path) -> None:
    rc, _ = _run_cli(["reproduce", "optimizer", "--out", str(tmp_path), "--no-figures"])
    assert rc == 0
    names = {p.name for p in tmp_path.iterdir()}
    assert {"optimizer.csv", "summary.json"} <= names
    assert not any(n.endswith(".png") for n in names)


def test_reproduce_unknown_experiment_errors(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "bogus", "--out", str(tmp_path / "x")])
    assert exc.value.code not in (0, None)
    assert "bogus" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    with pytest.raises(ValueError, match="bogus"):
        reproduce.run("bogus", tmp_path / "y", log=lambda _: None)
    assert not (tmp_path / "y").exists()


def test_console_script_rejects_unknown_experiment(tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("sp-gym")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "sp_gym.cli"]
    res = subprocess.run([*cmd, "reproduce", "bogus", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2  # argparse usage error
    assert "invalid choice" in res.stderr


def test_rollout_prints_json_safety_summary(capsys) -> None:
    rc = main(["rollout", "--steps", "20"])
    assert rc == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["env"] == "sp_gym/ArmMotor-v0"
    assert stats["eps"] == 0.005 and stats["filter"] == "qp" and stats["seed"] == 0
    assert stats["safety/episode_steps"] == 20
    assert isinstance(stats["safety/violation"], bool)
    assert stats["safety/violation"] == (stats["safety/violating_steps"] > 0)
    assert stats["safety/time_unsafe"] == pytest.approx(0.01 * stats["safety/violating_steps"])
    for key in ("safety/min_margin", "safety/min_h", "safety/min_V"):
        assert isinstance(stats[key], float) and math.isfinite(stats[key])
    assert stats["safety/min_margin_constraint"] != ""
    # from rest on q1 = q1_min under the filter: no violation
    assert stats["safety/violation"] is False
    assert stats["safety/min_margin"] >= -1e-6


def test_rollout_is_deterministic(capsys) -> None:
    outs = []
    for _ in range(2):
        assert main(["rollout", "--steps", "10", "--env", "sp_gym/Toy-v0", "--eps", "0.1",
                     "--filter", "none", "--seed", "3"]) == 0
        outs.append(json.loads(capsys.readouterr().out))
    assert outs[0] == outs[1]
    assert outs[0]["env"] == "sp_gym/Toy-v0" and outs[0]["eps"] == 0.1
    assert outs[0]["filter"] == "none" and outs[0]["safety/episode_steps"] == 10
