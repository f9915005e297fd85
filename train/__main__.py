"""`python -m icarus_jax.train`: see train/cli.py."""

import sys

from icarus_jax.train.cli import main

sys.exit(main())
