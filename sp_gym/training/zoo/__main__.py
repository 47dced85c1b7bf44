"""``python -m sp_gym.training.zoo [ALGO]``: print the path of ALGO's rl-zoo3 file."""

import sys

from sp_gym.training.zoo import main

sys.exit(main())
