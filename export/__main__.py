"""`python -m icarus_jax.export`: see `icarus_jax.export.cli`."""

import sys

from icarus_jax.export.cli import main

sys.exit(main())
