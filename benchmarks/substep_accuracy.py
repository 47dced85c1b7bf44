"""Integration error against the number of sub-steps and eps (the data behind ``n_substeps``).

    python benchmarks/substep_accuracy.py [--system arm|toy|plant] [--sequences 20]

For each eps, the largest relative error (Euclidean norm of the full state, as in
``tests/test_integrator.py``) after 1 s of piecewise-constant inputs, over ``--sequences`` input
sequences (seeds 0, 1, ...; pieces of 1, 2, 5 and 10 control steps in turn, inputs uniform in the
accuracy cases' range), against the same integrator with 300 sub-steps. The columns use exactly
``n`` sub-steps (the order-reduction raise of :func:`sp_gym.integrate.n_substeps` switched off;
the plant's explicit-rate raise stays); the last column is the env default with the raise.
The 300-sub-step solution itself is checked
against the Radau / event-based reference in the test suite. Deterministic.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import CASES, rel_error  # noqa: E402

from sp_gym.integrate import Integrator  # noqa: E402

EPS = {
    "arm": (1e-5, 1e-4, 2e-4, 3e-4, 5e-4, 1e-3, 2e-3, 1e-2, 1e-1),
    "toy": (1e-4, 1e-3, 3e-3, 5e-3, 1e-2, 3e-2, 1e-1),
    "plant": (1e-3, 1e-2, 1e-1, 0.5),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", choices=sorted(CASES), default="arm")
    ap.add_argument("--sequences", type=int, default=20)
    args = ap.parse_args()
    case = CASES[args.system]
    system = case.system()
    bare = type(f"{type(system).__name__}WithoutRaise", (type(system),),
                {"stiff_substep_factor": 1.0})()
    ns = sorted({max(2, case.substeps - 1), case.substeps, case.substeps + 1, 2 * case.substeps})
    seqs = [case.actions(seed=s, hold=(1, 2, 5, 10)[s % 4]) for s in range(args.sequences)]

    def final(sys_, eps: float, n: int, actions: np.ndarray) -> tuple[np.ndarray, int]:
        it = Integrator(sys_, eps, 0.01, n)
        it.y[:] = case.y0
        for a in actions:
            it.step(np.ascontiguousarray(a, dtype=np.float64))
        return it.y.copy(), it.n_sub

    print(f"{args.system}: max relative error after 1 s over {len(seqs)} input sequences "
          "(vs 300 sub-steps)")
    print("| eps | " + " | ".join(f"{n} sub-steps" for n in ns) + " | default (sub-steps) |")
    print("|---" * (len(ns) + 2) + "|")
    for eps in EPS[args.system]:
        errs = np.zeros(len(ns) + 1)
        n_default = case.substeps
        for actions in seqs:
            ref, _ = final(system, eps, 300, actions)
            row = [rel_error(final(bare, eps, n, actions)[0], ref) for n in ns]
            y, n_default = final(system, eps, case.substeps, actions)
            errs = np.maximum(errs, row + [rel_error(y, ref)])
        cells = [f"{e:.2e}" for e in errs[:-1]] + [f"{errs[-1]:.2e} ({n_default})"]
        print(f"| {eps:g} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
