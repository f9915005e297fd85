"""`python -m icarus_jax.eval`: see `icarus_jax.eval.cli`."""

import sys

from icarus_jax.eval.cli import main

sys.exit(main())
