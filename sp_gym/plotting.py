"""Figures for the paper's experiments (matplotlib imported lazily, Agg backend)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from sp_gym.experiments import SweepResult, toy_feedback
from sp_gym.safety.composite import feedback_policy
from sp_gym.systems.arm import ArmSystem
from sp_gym.systems.toy import ToySystem


def _plt() -> Any:
    try:
        import matplotlib
    except ImportError as err:  # pragma: no cover
        raise ImportError('figures need matplotlib: pip install "sp-gym[plot]"') from err
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path, dpi: int) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    _plt().close(fig)
    return path


def _colours(n: int, cmap: str) -> list[Any]:
    plt = _plt()
    cm = plt.get_cmap(cmap)
    return [cm(v) for v in np.linspace(0.15, 0.95, max(n, 1))]


def toy_phase_plane(results: list[SweepResult], path: Path) -> Path:
    """Level sets of V, the boundary V = 0, x = +-beta, the manifold z_eq(x, pi(x)) and the
    trajectories."""
    plt = _plt()
    toy = ToySystem()
    beta = toy.params.beta
    fb = toy_feedback()
    xs = np.linspace(-1.2 * beta, 1.2 * beta, 241)
    zs = np.linspace(-3.5, 3.5, 281)
    policy = feedback_policy(toy, fb)
    pol = np.array([policy(np.array([x]))[0] for x in xs])
    zeq = pol + xs
    X, Z = np.meshgrid(xs, zs)
    V = (beta ** 2 - X ** 2) - 0.5 * (Z - zeq[None, :]) ** 2
    fig, ax = plt.subplots(figsize=(7, 5.5))
    cs = ax.contour(X, Z, V, levels=np.linspace(-3, 1, 9), cmap="Greys", linewidths=0.6)
    ax.clabel(cs, fontsize=7, fmt="%.1f")
    ax.contour(X, Z, V, levels=[0.0], colors="k", linewidths=2.0)
    ax.axvline(-beta, ls="--", color="k", lw=1)
    ax.axvline(beta, ls="--", color="k", lw=1)
    ax.plot(xs, zeq, "--", color="tab:blue", lw=1.5, label=r"$z^{eq}(x, \pi(x))$")
    styles = ["-", "-"]
    for res in results:
        cols = _colours(len(res.eps), "viridis")
        for e, r, c in zip(res.eps, res.runs, cols):
            safe = r.safe(res.tol)
            ax.plot(r.y[:, 0], r.y[:, 1], styles[0] if safe else "--", color=c, lw=1.3,
                    label=f"eps={e:g}" if res is results[0] else None)
        ax.plot(*res.runs[0].y[0], "ko", ms=4)
    ax.set_xlim(xs[0], xs[-1])
    ax.set_ylim(zs[0], zs[-1])
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_title("Toy: composite CBF V (V=0 black), trajectories (dashed = unsafe)")
    ax.legend(fontsize=7, loc="upper left")
    return _save(fig, path, 120)


def arm_figures(res: SweepResult, path: Path) -> Path:
    """h(t), q(t) and the joint-space paths with the unsafe regions shaded."""
    plt = _plt()
    arm = ArmSystem()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    cols = _colours(len(res.eps), "cool")
    for e, r, c in zip(res.eps, res.runs, cols):
        ls = "-" if r.safe(res.tol) else "-."
        col = c if r.safe(res.tol) else "tab:red"
        axes[0].plot(r.t, r.h, ls, color=col, lw=1, label=f"{e:.4f}")
        axes[1].plot(r.t, np.degrees(r.y[:, 0]), ls, color=col, lw=1)
        axes[1].plot(r.t, np.degrees(r.y[:, 1]), ls, color=col, lw=1, alpha=0.6)
        axes[2].plot(np.degrees(r.y[:, 0]), np.degrees(r.y[:, 1]), ls, color=col, lw=1)
    axes[0].axhline(0, color="k", lw=0.8)
    axes[0].set_ylim(-1, max(5.0, min(40.0, float(np.max(res.runs[0].h)))))
    axes[0].set_xlabel("t (s)")
    axes[0].set_ylabel("h(q, w)")
    axes[0].legend(title="eps (H)", fontsize=6, ncol=2)
    axes[1].set_xlabel("t (s)")
    axes[1].set_ylabel("q1, q2 (deg)")
    q1 = np.linspace(-20, 200, 300)
    q2 = np.linspace(-100, 100, 240)
    Q1, Q2 = np.meshgrid(q1, q2)
    values = arm.kernels.constraint_values
    assert values is not None, "completed kernels always have constraint_values"
    x = np.zeros((Q1.size, 4))  # (q1, q2, 0, 0): the constraints at rest
    x[:, 0], x[:, 1] = np.radians(Q1).ravel(), np.radians(Q2).ravel()
    c = np.empty((Q1.size, arm.n_constraints))
    p = arm.p_kernel
    for k in range(Q1.size):  # (rows of x and c: no array made per point)
        values(x[k], p, c[k])
    worst = c.min(axis=1).reshape(Q1.shape)
    axes[2].contourf(Q1, Q2, worst, levels=[-1e9, 0.0], colors=["#f4a6a6"])
    axes[2].set_xlabel("q1 (deg)")
    axes[2].set_ylabel("q2 (deg)")
    axes[2].set_title("joint space (red: unsafe)")
    fig.suptitle(f"Arm with joint motors, PD + {res.params['method']} filter on the reduced model "
                 "(dash-dotted red: violation)")
    return _save(fig, path, 110)


def optimizer_figure(res: SweepResult, path: Path) -> Path:
    """h(t) for every eps (green to red) against the exact CBF-QP (dashed black)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    cols = _colours(len(res.eps), "RdYlGn_r")
    for e, r, c in zip(res.eps, res.runs, cols):
        ax.plot(r.t, r.h, "-" if r.safe(res.tol) else "-.", color=c, lw=1)
    ax.plot(res.baseline.t, res.baseline.h, "--", color="k", lw=1.5, label="CBF-QP (eps -> 0)")
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("h(x)")
    ax.set_ylim(-0.5, 4.5)
    ax.set_title(f"Plant + primal-dual flow, eps in [{res.eps[0]:g}, {res.eps[-1]:g}] "
                 "(dash-dotted: unsafe)")
    ax.legend()
    return _save(fig, path, 120)


def violation_summary(results: dict[str, SweepResult | list[SweepResult]], path: Path) -> Path:
    """Minimum margin against eps per experiment, with critical eps and eps_bar marked."""
    plt = _plt()
    flat = []
    for v in results.values():
        flat.extend(v if isinstance(v, list) else [v])
    fig, axes = plt.subplots(1, len(flat), figsize=(4 * len(flat), 3.5))
    axes = np.atleast_1d(axes)
    for ax, res in zip(axes, flat):
        ax.plot(res.eps, res.min_margin, "o-")
        ax.axhline(0, color="k", lw=0.6)
        if res.critical.value is not None:
            ax.axvline(res.critical.value, color="tab:red", ls="--", lw=1, label="critical eps")
        if res.eps_bar > 0 and math.isfinite(res.eps_bar):
            ax.axvline(res.eps_bar, color="tab:green", ls=":", lw=1, label="eps_bar")
        ax.set_title(res.name)
        ax.set_xlabel("eps")
        ax.set_ylabel("min margin")
        ax.legend(fontsize=7)
    return _save(fig, path, 110)
