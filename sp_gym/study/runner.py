"""Run a study's trials on Ray (core tasks): a local Ray by default, or an existing cluster.

Each trial is one Ray task requesting one CPU (torch and the kernels single-threaded) that runs
:func:`sp_gym.study.trial.run_trial`, retried by Ray up to ``max_failures`` times when its
worker process dies (killed, out of memory, node lost). Where the task runs on the driver's own
node it writes straight into ``DIR/trials/<id>``, so a retry (or the next ``sp-gym study run``)
resumes from the newest training checkpoint there. On another node (a cluster without a shared
filesystem) it works in a node-local scratch directory, starting from what ``DIR`` holds of the
trial, and returns the finished directory to the driver as bytes, which the driver unpacks into
``DIR``: a cluster run leaves the same ``DIR``. A retry on the same node resumes from the
scratch directory's checkpoints; one on another node starts again from what ``DIR`` held.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sp_gym.errors import SPGymError
from sp_gym.study.spec import Study, StudyError, Trial, load_study
from sp_gym.study.trial import (
    TRIAL_JSON,
    check_trial_dir,
    is_done,
    pack,
    run_trial,
    unpack,
)

INSTALL_HINT = "pip install -c constraints.txt -e '.[distributed]'"


class RayMissingError(SPGymError):
    """Ray is not installed (the ``distributed`` extra)."""


def import_ray() -> Any:
    """``import ray``, or :class:`RayMissingError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise RayMissingError(f"sp-gym study run needs Ray, which is not installed: "
                              f"{INSTALL_HINT}") from None
    return ray


def scratch_dir(out: Path, trial: Trial) -> Path:
    """The node-local directory a trial works in off the driver's node."""
    key = hashlib.sha256(str(out.resolve()).encode()).hexdigest()[:12]
    return Path(tempfile.gettempdir()) / "sp_gym_study" / key / trial.id


def trial_task(trial: Trial, out: str, driver_node: str | None,
               snapshot: bytes | None) -> dict[str, Any]:
    """The Ray task of one trial (see the module docstring); returns the trial's summary and,
    off the driver's node, its directory as ``payload`` bytes."""
    import ray

    node = ray.get_runtime_context().get_node_id()
    t0 = time.time()
    if driver_node is not None and node == driver_node:
        summary = run_trial(trial, Path(out) / "trials" / trial.id, node)
        return {"summary": summary, "node": node, "payload": None, "seconds": time.time() - t0}
    tdir = scratch_dir(Path(out), trial)
    if (tdir / TRIAL_JSON).is_file() and json.loads(
            (tdir / TRIAL_JSON).read_text()) != trial.to_json():
        shutil.rmtree(tdir)  # an older version of the trial (DIR's copy was deleted to rerun)
    if snapshot is not None and not (tdir / "checkpoints").is_dir():
        unpack(snapshot, tdir)
    summary = run_trial(trial, tdir, node)
    return {"summary": summary, "node": node, "payload": pack(tdir),
            "seconds": time.time() - t0}


def _snapshot(tdir: Path) -> bytes | None:
    """What ``DIR`` holds of a half-finished trial, to ship to another node (``None``: nothing
    worth shipping, i.e. no checkpoint and no finished training)."""
    if (tdir / "checkpoints").is_dir() or (tdir / "model.zip").is_file():
        return pack(tdir)
    return None


def _check_reachable(address: str | None, timeout: float = 5.0) -> None:
    """A ``HOST:PORT`` or ``ray://HOST:PORT`` address must accept a TCP connection (Ray itself
    would retry a dead address for minutes); ``auto`` and ``None`` are left to Ray."""
    import socket

    if address is None or address == "auto":
        return
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise StudyError(f"--address {address}: expected auto, HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise StudyError(f"--address {address}: nothing answers there ({exc.strerror or exc}); "
                         "start the cluster with `ray start --head` (its port, or ray:// and "
                         "the client port 10001), or leave --address out for a local "
                         "Ray") from None


def run_study(study_file: str | Path, out: str | Path, address: str | None = None,
              max_concurrent: int | None = None, max_failures: int | None = None,
              log: Callable[[str], None] = print) -> int:
    """Run (or resume) a study into ``out``; return 0 when every trial finished, 1 when some
    failed, 130 on Ctrl-C. ``study.csv``, ``report.md`` and ``violation_rate.png`` are
    rebuilt from the finished trials at the end.

    Args:
        study_file: the study yaml (:mod:`sp_gym.study.spec`).
        out: the study directory; trials with a ``done`` marker there are not rerun.
        address: ``None`` starts a local Ray inside the command (``num_cpus`` from
            ``max_concurrent``, or the machine's CPUs); ``auto`` or ``ray://HOST:PORT`` joins
            an existing cluster.
        max_concurrent: most trials running at once (default: the CPUs Ray has).
        max_failures: retries of a trial whose worker dies (default: the study's, 2).
    """
    from sp_gym.study.report import write_report
    from sp_gym.training.common import atomic_write

    if max_concurrent is not None and max_concurrent < 1:
        raise StudyError(f"--max-concurrent must be >= 1, got {max_concurrent}")
    if max_failures is not None and max_failures < 0:
        raise StudyError(f"--max-failures must be >= 0, got {max_failures}")
    study: Study = load_study(study_file)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise StudyError(f"--out {out} exists and is not a directory")
    for t in study.trials:
        check_trial_dir(t, out / "trials" / t.id)
    retries = study.max_failures if max_failures is None else max_failures
    total = len(study.trials)
    pending = [t for t in study.trials if not is_done(out / "trials" / t.id)]
    ray = import_ray() if pending else None
    if pending:
        _check_reachable(address)
    (out / "trials").mkdir(parents=True, exist_ok=True)
    atomic_write(out / "study.yaml", study.source)
    done = total - len(pending)
    log(f"study: {total} trials, {done} already done, {len(pending)} to run -> {out}")
    failed: list[str] = []
    if pending:
        result = _run_on_ray(ray, pending, out, address, max_concurrent, retries, done, total,
                             log)
        if result is None:
            return 130
        failed = result
    write_report(out, log=log)
    if failed:
        log(f"study: {len(failed)} trials failed ({', '.join(failed)}); see "
            f"{out / 'trials'}/<id>/trial.log, then run the same command again")
        return 1
    return 0


def _run_on_ray(ray: Any, pending: list[Trial], out: Path, address: str | None,
                max_concurrent: int | None, retries: int, done: int, total: int,
                log: Callable[[str], None]) -> list[str] | None:
    """Run ``pending`` on Ray; return the ids of failed trials (``None`` on Ctrl-C)."""
    init: dict[str, Any] = {"include_dashboard": False, "configure_logging": False}
    if address is None:
        init["num_cpus"] = max_concurrent or os.cpu_count() or 1
    else:
        init["address"] = address
    running: dict[Any, tuple[Trial, float]] = {}
    for attempt in (1, 2):
        try:
            ray.init(**init)
            break
        except ConnectionError as exc:
            raise StudyError(f"--address {address}: cannot join a Ray cluster ({exc}); start "
                             "one with `ray start --head`, or leave --address out for a local "
                             "Ray") from None
        except Exception as exc:  # noqa: BLE001 (Ray raises a bare Exception on a slow start)
            # a local Ray gives its raylet 30 s to register: an overloaded machine can miss it
            ray.shutdown()
            if attempt == 2 or address is not None:
                raise StudyError(f"Ray did not start ({exc}); run the same command again (on "
                                 "a loaded machine, with fewer --max-concurrent)") from None
            log(f"study: Ray did not start ({exc}); trying once more")
    try:
        client = address is not None and address.startswith("ray://")
        driver_node = None if client else ray.get_runtime_context().get_node_id()
        limit = max_concurrent or max(int(ray.cluster_resources().get("CPU", 1)), 1)
        task = ray.remote(trial_task).options(num_cpus=1, max_retries=retries,
                                              retry_exceptions=False)
        queue = list(pending)
        failed: list[str] = []
        started = 0
        while queue or running:
            while queue and len(running) < limit:
                t = queue.pop(0)
                tdir = out / "trials" / t.id
                # a task placed on another node starts from DIR's copy of the trial
                snap = _snapshot(tdir) if tdir.is_dir() else None
                ref = task.remote(t, str(out.resolve()), driver_node, snap)
                started += 1
                running[ref] = (t, time.time())
                log(f"[start {started}/{len(pending)}] {t.id}")
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                t, t0 = running.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    failed.append(t.id)
                    cause = getattr(exc, "cause", None) or exc
                    first = (str(cause).strip().splitlines() or [type(cause).__name__])[-1]
                    log(f"[failed] {t.id}: {first}")
                    continue
                how = " (resumed from a checkpoint)" if result["summary"].get("resumed") else ""
                if result["payload"] is not None:
                    unpack(result["payload"], out / "trials" / t.id)
                    how += f" on node {result['node'][:8]}, shipped to {out}"
                done += 1
                log(f"[done {done}/{total}] {t.id} in {time.time() - t0:.0f} s{how}")
        return failed
    except KeyboardInterrupt:
        log("study: interrupted; stopping the running trials (their newest checkpoints stay; "
            "run the same command again to resume)")
        for ref in running:
            ray.cancel(ref, force=True)
        return None
    finally:
        # a second Ctrl-C during shutdown would leave Ray's processes behind
        prev = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            ray.shutdown()
        finally:
            signal.signal(signal.SIGINT, prev)


def main_run(study_file: str, out: str, address: str | None, max_concurrent: int | None,
             max_failures: int | None) -> int:
    """``sp-gym study run``: :func:`run_study` with progress on stdout."""
    return run_study(study_file, out, address, max_concurrent, max_failures,
                     log=lambda line: print(line, flush=True, file=sys.stdout))
