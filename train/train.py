"""``python train/train.py ...``: the same command as ``sp-gym train`` (see
:mod:`sp_gym.training.train` for its arguments and files)."""

import sys

from sp_gym.training.train import main

if __name__ == "__main__":
    sys.exit(main())
