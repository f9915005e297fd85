"""icarus_jax: gate racing for an MJX quadrotor, trained end to end by one compiled PPO program."""

import os as _os

__version__ = "0.1.0"

# In a source checkout, envs/, train/ and eval/ sit beside this package and are installed as
# icarus_jax.envs/.train/.eval (pyproject's package-dir). When the checkout itself is on sys.path
# (running from the repo root shadows an installed copy), find them there under the same names.
_root = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
if _os.path.isfile(_os.path.join(_root, "pyproject.toml")) and _os.path.isdir(_os.path.join(_root, "envs")):
    if _root not in __path__:
        __path__.append(_root)
