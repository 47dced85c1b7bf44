"""One trial of a study, in-process: ``sp-gym train`` then ``sp-gym evaluate`` into its directory.

A trial directory holds ``trial.json`` (what the trial is: :meth:`Trial.to_json`), its
``hyperparams.yaml``, everything ``sp-gym train`` writes (``model.zip``, ``config.json``,
``checkpoints/``, ...), ``eval.csv``, ``trial.log`` (the commands' output) and, written last
and atomically, ``done``. While a trial runs, ``running.json`` names the process (pid, host).
A directory without ``done`` is a half-finished trial: running it again resumes training from
the newest checkpoint (``sp-gym train --resume``), or skips training when it had finished.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import socket
import tarfile
import time
from pathlib import Path
from typing import Any

import yaml

from sp_gym.study.spec import StudyError, Trial

DONE = "done"
TRIAL_JSON = "trial.json"
RUNNING = "running.json"
LOG = "trial.log"


def is_done(tdir: Path) -> bool:
    """Whether ``tdir`` holds a finished trial (its ``done`` marker)."""
    return (tdir / DONE).is_file()


def check_trial_dir(trial: Trial, tdir: Path) -> None:
    """Refuse a trial directory that holds another trial (other settings in ``trial.json``)."""
    path = tdir / TRIAL_JSON
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError:
        raise StudyError(f"{path} is not valid JSON; delete {tdir} to run the trial "
                         "again") from None
    new = trial.to_json()
    if old != new:
        keys = sorted(k for k in {*old, *new} if old.get(k) != new.get(k))
        raise StudyError(
            f"trial {trial.id} in {tdir.parent.parent} was run with other settings "
            f"({', '.join(keys)} differ); use another --out, or delete {tdir} to rerun it")


def training_finished(trial: Trial, tdir: Path) -> bool:
    """Whether ``sp-gym train`` finished in ``tdir``: ``model.zip`` and a ``config.json`` that
    counts ``trial.timesteps`` steps."""
    cfg = tdir / "config.json"
    if not (tdir / "model.zip").is_file() or not cfg.is_file():
        return False
    try:
        return int(json.loads(cfg.read_text()).get("num_timesteps", -1)) >= trial.timesteps
    except (json.JSONDecodeError, TypeError, ValueError):
        return False


def drop_torn_checkpoints(trial: Trial, tdir: Path) -> list[Path]:
    """Delete the newest checkpoints that a killed process left half-written
    (:func:`sp_gym.training.train.torn_checkpoint`); return the deleted files. (A trial's
    directory is the study's to manage; ``sp-gym train --resume`` by hand sets them aside.)"""
    from sp_gym.training.train import newest_checkpoint, torn_checkpoint

    normalize, off_policy = bool(trial.hyperparams.get("normalize")), trial.algo != "ppo"
    dropped: list[Path] = []
    while (ckpt := newest_checkpoint(tdir)) is not None:
        if torn_checkpoint(ckpt, normalize, off_policy) is None:
            break
        steps = ckpt.stem.split("_")[1]
        for p in ckpt.parent.glob(f"model_*_{steps}_steps.*"):
            p.unlink()
            dropped.append(p)
        ckpt.unlink(missing_ok=True)
        dropped.append(ckpt)
    return dropped


def run_trial(trial: Trial, tdir: Path, node: str | None = None) -> dict[str, Any]:
    """Train and evaluate ``trial`` in ``tdir`` (resuming what is there); return a summary
    (also written to ``tdir/done``; ``node``: the Ray node id it ran on, recorded there).

    The output of both commands goes to ``tdir/trial.log`` (appended). Raises
    :class:`sp_gym.errors.SPGymError` where a command rejects its input.
    """
    from sp_gym._background import prefer_foreground
    from sp_gym.training import evaluate, train
    from sp_gym.training.common import atomic_write, write_json

    prefer_foreground()  # a trial steps millions of times: the machine code from the start
    tdir.mkdir(parents=True, exist_ok=True)
    check_trial_dir(trial, tdir)
    if is_done(tdir):
        return json.loads((tdir / DONE).read_text())
    write_json(tdir / TRIAL_JSON, trial.to_json())
    hp_file = tdir / "hyperparams.yaml"
    atomic_write(hp_file, yaml.safe_dump({trial.env: trial.hyperparams}, sort_keys=False))
    write_json(tdir / RUNNING, {"pid": os.getpid(), "host": socket.gethostname(),
                                "started": time.time()})
    t0 = time.time()
    resumed = False
    with open(tdir / LOG, "a") as log, contextlib.redirect_stdout(log), \
            contextlib.redirect_stderr(log):
        if not training_finished(trial, tdir):
            for p in drop_torn_checkpoints(trial, tdir):
                print(f"== dropped {p} (half-written by a killed process)", flush=True)
            argv = trial.train_argv(tdir, hp_file)
            resumed = train.newest_checkpoint(tdir) is not None
            argv.append("--resume" if resumed else "--overwrite")
            print(f"== sp-gym train {' '.join(argv)}", flush=True)
            train.run(argv)
        t1 = time.time()
        argv = trial.eval_argv(tdir)
        print(f"== sp-gym evaluate {' '.join(argv)}", flush=True)
        evaluate.evaluate(argv)
    summary = {"id": trial.id, "fingerprint": trial.fingerprint(), "host": socket.gethostname(),
               "node": node,
               "resumed": resumed, "train_seconds": round(t1 - t0, 2),
               "eval_seconds": round(time.time() - t1, 2), "finished": time.time()}
    (tdir / RUNNING).unlink(missing_ok=True)
    write_json(tdir / DONE, summary)
    return summary


# ---------------------------------------------------------------------------------------------
# Shipping a trial directory between nodes (no shared filesystem)
# ---------------------------------------------------------------------------------------------

#: Not shipped: TensorBoard event files (large, and the CSV logs hold the same numbers).
SKIP_DIRS = ("tb",)


def pack(tdir: Path) -> bytes:
    """A trial directory as gzip'd tar bytes (without ``tb/`` and ``running.json``)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for path in sorted(tdir.rglob("*")):
            rel = path.relative_to(tdir)
            if rel.parts[0] in SKIP_DIRS or rel.name == RUNNING or not path.is_file():
                continue
            tar.add(path, arcname=str(rel), recursive=False)
    return buf.getvalue()


def unpack(data: bytes, tdir: Path) -> None:
    """Replace ``tdir`` with the trial directory in ``data`` (extracted beside it, then swapped
    in by renames: a crash leaves the old or the new directory, plus a stray ``.incoming``)."""
    incoming = tdir.with_name(f".{tdir.name}.incoming")
    shutil.rmtree(incoming, ignore_errors=True)
    incoming.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        tar.extractall(incoming, filter="data")
    old = tdir.with_name(f".{tdir.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if tdir.exists():
        os.replace(tdir, old)
    os.replace(incoming, tdir)
    shutil.rmtree(old, ignore_errors=True)
