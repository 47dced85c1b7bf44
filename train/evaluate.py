"""``python train/evaluate.py ...``: the same command as ``sp-gym evaluate`` (see
:mod:`sp_gym.training.evaluate` for its arguments and files)."""

import sys

from sp_gym.training.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
