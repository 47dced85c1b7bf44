"""sp_gym speed benchmarks: ratios against baselines measured in the same process.

Run from a checkout: ``python benchmarks/run.py`` (``--quick`` for a short run). Prints a table
and rewrites its section of ``benchmarks/results.md`` (the dated notes below it are kept).
Absolute times on shared machines drift; the ratios are
what to compare. Every timing is the median of several interleaved repeats, and every compiled
path is warmed up first (numba compilation is not timed).
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np

import sp_gym  # noqa: F401
from sp_gym.envs.vector import SlowFastVectorEnv
from sp_gym.integrate import Integrator
from sp_gym.safety.filters import CBFFilter, OSQPFilter, apply_filter, filter_feedback
from sp_gym.systems import ArmSystem
from sp_gym.systems.arm import pd_voltage
from sp_gym.wrappers import CBFSafetyFilter

RNG = np.random.default_rng(0)
#: Vector-env repeats run VECTOR_STEPS * n / N steps (about 0.5 s at N = 4096): the host's load
#: on these shared machines changes over seconds, and short repeats sampled single slow spells.
VECTOR_STEPS = 100


def time_loop(fn: Callable[[int], None], n: int, repeats: int) -> float:
    """Median seconds per iteration of ``fn(i)`` over ``repeats`` runs of ``n`` iterations."""
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        for i in range(n):
            fn(i)
        out.append((time.perf_counter() - t) / n)
    return statistics.median(out)


def time_interleaved(loops: dict[str, tuple[Callable[[int], None], int]],
                     repeats: int) -> dict[str, float]:
    """:func:`time_loop` for several loops ``{name: (fn, n)}``, their repeats interleaved
    (round robin), so that a slow spell of the shared host hits all of them alike."""
    times: dict[str, list[float]] = {name: [] for name in loops}
    for _ in range(repeats):
        for name, (fn, n) in loops.items():
            times[name].append(time_loop(fn, n, 1))
    return {name: statistics.median(ts) for name, ts in times.items()}


def env_stepper(env: gym.Env, actions: np.ndarray) -> Callable[[int], None]:
    env.reset(seed=0)
    m = len(actions)

    def fn(i: int) -> None:
        _, _, term, trunc, _ = env.step(actions[i % m])
        if term or trunc:
            env.reset()

    return fn


def pd_actions_stepper(env: gym.Env) -> Callable[[int], None]:
    """The paper's PD nominal (computed from the state each step) as the agent's action."""
    base = env.unwrapped
    env.reset(seed=0, options={"state": np.zeros(6)})
    target = np.array([math.pi, 0.0])
    out = np.empty(2)
    p = base.system.p

    def fn(i: int) -> None:
        pd_voltage(base.integrator.x, target, 10.0, 4.0, p, out)
        _, _, term, trunc, _ = env.step(out)
        if term or trunc or i % 1000 == 999:
            env.reset(seed=0, options={"state": np.zeros(6)})

    return fn


def vector_rows(env_id: str, eps: float, sizes: tuple[int, ...], parallel: tuple[int, ...],
                n: int, reps: int, add: Callable[[str, str, str], None],
                generic: tuple[tuple[int, int], ...] = ()) -> None:
    """Throughput of the native vector env of ``env_id`` (one process at each of ``sizes``, two
    processes at each of ``parallel``) against gymnasium's ``SyncVectorEnv`` of 16 envs, all
    interleaved in one timing loop; random actions over the whole action space. ``generic``:
    ``(N, workers)`` configurations also timed with the lane-parallel stepper switched off
    (``SlowFastVectorEnv.use_lanes = False``), as the ratio of the two."""
    name = env_id.split("/")[1]
    print(f"== {name} vector throughput (eps={eps:g}, random actions), env-steps/s")
    sync = gym.vector.SyncVectorEnv([lambda: gym.make(env_id, eps=eps) for _ in range(16)])
    sync.reset(seed=0)
    space = sync.single_action_space
    sync_acts = RNG.uniform(space.low, space.high, (16, space.shape[0])).astype(np.float32)
    sync.step(sync_acts)
    loops: dict[str, tuple[Callable[[int], None], int]] = {
        "sync": (lambda i: sync.step(sync_acts), max(n // 4, 20))}
    configs = ([(size, 1, True) for size in sizes] + [(size, 2, True) for size in parallel]
               + [(size, workers, False) for size, workers in generic])
    venvs = []
    for size, workers, lanes in configs:
        SlowFastVectorEnv.use_lanes = lanes
        try:
            venv = gym.make_vec(env_id, num_envs=size, workers=workers,
                                vectorization_mode="vector_entry_point", eps=eps)
        finally:
            SlowFastVectorEnv.use_lanes = True
        venv.reset(seed=0)
        acts = RNG.uniform(space.low, space.high, (size, space.shape[0]))
        venv.step(acts)
        venvs.append(venv)
        loops[f"{size}/{workers}/{lanes}"] = ((lambda v, a: lambda i: v.step(a))(venv, acts),
                                              max(5, min(2000, (VECTOR_STEPS * n) // size)))
    vec_t = time_interleaved(loops, reps)
    sync_rate = 16 / vec_t["sync"]
    add(f"SyncVectorEnv(16 x {name})", f"{sync_rate:,.0f}/s", "baseline")
    for size, workers, lanes in configs:
        rate = size / vec_t[f"{size}/{workers}/{lanes}"]
        label = (f"{name} native vector env, N={size}"
                 + (f", workers={workers}" if workers > 1 else ""))
        if lanes:
            add(label, f"{rate:,.0f}/s", f"{rate / sync_rate:.1f}x SyncVectorEnv(16)")
        else:
            key = f"{size}/{workers}/True"
            fast = size / vec_t[key] if key in vec_t else math.nan
            add(label + ", generic stepper (use_lanes=False)", f"{rate:,.0f}/s",
                f"{rate / sync_rate:.1f}x SyncVectorEnv(16); lane-parallel stepper "
                f"{fast / rate:.2f}x faster")
    for venv in venvs:
        venv.close()
    sync.close()


BEGIN = "<!-- benchmarks/run.py: begin (rewritten by each run) -->"
END = "<!-- benchmarks/run.py: end -->"


def write_section(path: Path, table: str) -> None:
    """Replace the run.py section of ``path`` (between :data:`BEGIN` and :data:`END`) with
    ``table``, keeping the rest of the file (the dated measurement notes) as it is; a file
    without the markers gets the section at its top."""
    old = path.read_text() if path.exists() else ""
    if BEGIN in old and END in old:
        head, rest = old.split(BEGIN, 1)
        new = head + table + rest.split(END, 1)[1]
    else:
        new = "# sp_gym benchmark results\n\n" + table + "\n" + old
    path.write_text(new)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer iterations")
    parser.add_argument("--out", default=str(Path(__file__).with_name("results.md")))
    args = parser.parse_args()
    n, reps = (1000, 3) if args.quick else (4000, 5)
    rows: list[tuple[str, str, str]] = []

    def add(name: str, value: str, note: str = "") -> None:
        rows.append((name, value, note))
        print(f"{name:<58} {value:>14}  {note}")

    # -- single env steps vs Pendulum-v1 -----------------------------------------------------
    pend = gym.make("Pendulum-v1")
    pend_fn = env_stepper(pend, RNG.uniform(-2, 2, (n, 1)).astype(np.float32))
    envs = {
        "sp_gym/ArmMotor-v0 (eps=1e-3)": gym.make("sp_gym/ArmMotor-v0", eps=1e-3),
        "sp_gym/Toy-v0 (eps=0.1)": gym.make("sp_gym/Toy-v0", eps=0.1),
        "sp_gym/PlantOptimizer-v0 (eps=0.05)": gym.make("sp_gym/PlantOptimizer-v0", eps=0.05),
    }
    fns = {}
    for name, env in envs.items():
        acts = RNG.uniform(env.action_space.low, env.action_space.high,
                           (n, env.action_space.shape[0])).astype(np.float32)
        fns[name] = env_stepper(env, acts)
        time_loop(fns[name], 50, 1)  # warm-up (compilation)
    time_loop(pend_fn, 50, 1)
    print("== single step vs gymnasium Pendulum-v1 (gym.make defaults, pre-sampled actions)")
    single_t = time_interleaved({"pendulum": (pend_fn, n), **{k: (fn, n) for k, fn in fns.items()}},
                                reps)
    t_pend = single_t["pendulum"]
    add("Pendulum-v1 step", f"{t_pend * 1e6:.2f} us", "baseline")
    for name in fns:
        t = single_t[name]
        add(f"{name} step / Pendulum-v1 step", f"{t / t_pend:.3f}", f"{t * 1e6:.2f} us")

    # -- filtered vs unfiltered ----------------------------------------------------------------
    print("== ArmMotor-v0 with CBFSafetyFilter vs unfiltered (eps=1e-3, rate='stage')")
    arm_acts = RNG.uniform(-60, 60, (n, 2)).astype(np.float32)
    raw = gym.make("sp_gym/ArmMotor-v0", eps=1e-3)
    raw_fn = env_stepper(raw, arm_acts)
    raw_pd = pd_actions_stepper(gym.make("sp_gym/ArmMotor-v0", eps=1e-3))
    time_loop(raw_pd, 50, 1)
    for method in ("qp", "half_sontag", "softplus"):
        filt = CBFSafetyFilter(gym.make("sp_gym/ArmMotor-v0", eps=1e-3), method=method)
        f_rand = env_stepper(filt, arm_acts)
        f_pd = pd_actions_stepper(CBFSafetyFilter(gym.make("sp_gym/ArmMotor-v0", eps=1e-3),
                                                  method=method))
        time_loop(f_rand, 50, 1)
        time_loop(f_pd, 50, 1)
        ft = time_interleaved({"f_rand": (f_rand, n), "r_rand": (raw_fn, n),
                               "f_pd": (f_pd, n), "r_pd": (raw_pd, n)}, reps)
        t_f, t_r = ft["f_rand"], ft["r_rand"]
        add(f"filtered/unfiltered, {method}, random actions U[-60,60]", f"{t_f / t_r:.2f}",
            f"{t_f * 1e6:.1f} vs {t_r * 1e6:.1f} us")
        t_f, t_r = ft["f_pd"], ft["r_pd"]
        add(f"filtered/unfiltered, {method}, paper's PD nominal", f"{t_f / t_r:.2f}",
            f"{t_f * 1e6:.1f} vs {t_r * 1e6:.1f} us")
    # the same stepper with fixed sub-steps (no adaptation): isolates the filter's own cost
    arm = ArmSystem()
    fb = filter_feedback(arm, "qp")
    n_min = gym.make("sp_gym/ArmMotor-v0").unwrapped.substeps  # the env's default minimum
    it_f = Integrator(arm, 1e-3, 0.01, n_min, fb, rtol=0.0)
    it_h = Integrator(arm, 1e-3, 0.01, n_min)
    for it in (it_f, it_h):
        it.step(arm_acts[0])

    def step_it(it: Integrator) -> Callable[[int], None]:
        def fn(i: int) -> None:
            if i % 1000 == 0:
                it.y[:] = 0.0
            it.step(arm_acts[i % n])
        return fn

    it_t = time_interleaved({"f": (step_it(it_f), n), "h": (step_it(it_h), n)}, reps)
    t_f, t_h = it_t["f"], it_t["h"]
    add(f"integrator only, qp at every stage / hold, fixed {it_h.n_sub} sub-steps",
        f"{t_f / t_h:.2f}", f"{t_f * 1e6:.2f} vs {t_h * 1e6:.2f} us")

    # -- per-call filter cost --------------------------------------------------------------------
    print("== per-call cost of each filter (arm, random states and nominals)")
    xs = np.column_stack([RNG.uniform(0.2, 2.8, n), RNG.uniform(-1, 1, n),
                          RNG.normal(0, 1, n), RNG.normal(0, 1, n)])
    uds = RNG.uniform(-60, 60, (n, 2))
    a_s = np.empty(n)
    b_s = np.empty((n, 2))
    for i in range(n):
        f0, g = arm.reduced_affine(xs[i])
        h, grad = arm.barrier(xs[i])
        a_s[i] = grad @ f0 + 10 * h - 0.1
        b_s[i] = g.T @ grad
    out = np.empty(2)
    for code, method in enumerate(("qp", "half_sontag", "softplus")):
        apply_filter(a_s[0], b_s[0], uds[0], code, 0.1, out)
        t = time_loop(lambda i, c=code: apply_filter(a_s[i], b_s[i], uds[i], c, 0.1, out), n, reps)
        add(f"{method}: compiled formula, called from Python", f"{t * 1e6:.2f} us", "given a, b")
        flt = CBFFilter(arm, method)
        t = time_loop(lambda i, f=flt: f(xs[i], uds[i]), n // 4, reps)
        add(f"{method}: CBFFilter(x, u_des) incl. model + barrier", f"{t * 1e6:.2f} us",
            "Python API")
    for label, kw in (("no bounds", {}), ("|u| <= 60 V", {"u_max": 60.0})):
        for comp in (False, True):
            flt = OSQPFilter(arm, components=comp, **kw)
            t = time_loop(lambda i, f=flt: f(xs[i], uds[i]), n // 8, reps)
            rows_txt = "9 HOCBF rows" if comp else "1 aggregated row"
            add(f"osqp: {rows_txt}, {label}", f"{t * 1e6:.1f} us", "incl. model + barrier")

    # -- cost of a control step as eps shrinks ---------------------------------------------------
    print("== ArmMotor-v0 step cost vs eps (integrator only, hold, random actions)")
    eps_its = {eps: Integrator(arm, eps, 0.01, n_min) for eps in (1e-1, 1e-2, 1e-3, 1e-4)}
    for it in eps_its.values():
        it.step(arm_acts[0])
    eps_t = time_interleaved({str(e): (step_it(it), n) for e, it in eps_its.items()}, 2 * reps)
    base_t = eps_t[str(1e-1)]
    for eps, it in eps_its.items():
        t = eps_t[str(eps)]
        add(f"eps={eps:g}: step cost / eps=0.1 step cost", f"{t / base_t:.2f}",
            f"{t * 1e6:.2f} us, {it.n_sub} sub-steps")

    # -- vector throughput -------------------------------------------------------------------
    arm_sizes = (16, 1024, 4096) if args.quick else (16, 1024, 4096, 16384)
    arm_parallel = (4096,) if args.quick else (4096, 16384)
    small_sizes = (16, 1024) if args.quick else (16, 1024, 16384)
    small_parallel = (4096,) if args.quick else (16384,)
    for env_id, eps, sizes, parallel in (
            ("sp_gym/ArmMotor-v0", 1e-3, arm_sizes, arm_parallel),
            ("sp_gym/Toy-v0", 0.1, small_sizes, small_parallel),
            ("sp_gym/PlantOptimizer-v0", 0.05, small_sizes, small_parallel)):
        generic = ((4096, 1), (4096, 2)) if env_id == "sp_gym/ArmMotor-v0" else ()
        vector_rows(env_id, eps, sizes, parallel, n, reps, add, generic)

    lines = [
        BEGIN, "",
        f"`python benchmarks/run.py{' --quick' if args.quick else ''}` on "
        f"{platform.processor() or platform.machine()}, "
        f"Python {platform.python_version()}, numpy {np.__version__}. Ratios are against baselines "
        "measured in the same process.", "",
        "| measurement | value | note |", "|---|---|---|",
    ]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    lines += ["", END]
    write_section(Path(args.out), "\n".join(lines))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
