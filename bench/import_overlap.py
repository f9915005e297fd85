"""JAX's backend started beside the imports or after them: launch to the train CLI's modules
imported and the devices ready.

    python -m bench.import_overlap --repeats 5

Each run is a fresh `python` process doing what the train CLI does before its config: the
runtime's `configure()` (the MuJoCo/MJX import, the cache) and the CLI's modules, then
`jax.devices()`. "after" is that as the CLI does it (the backend starts at its first use);
"beside" first asks for the devices on a thread, so that the backend's start (on a GPU: the CUDA
client, its libraries and memory pool, in JAX's C++ code) can overlap the imports, and the main
thread's first use waits for it (JAX's own lock). The two alternate, so a machine's slow minute
falls on both; medians are printed. A gain here is what would put that thread into `configure()`.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from bench.common import alternating, child_json, print_table, write_json

CHILD = r'''
import json, sys, time
t0 = float(sys.argv[1])
if sys.argv[2] == "beside":
    import threading
    import jax
    threading.Thread(target=jax.devices, name="backend").start()
from icarus_jax import runtime
runtime.configure(gl=False)
from icarus_jax.train import cli, loop  # noqa: F401
t1 = time.time()
import jax
jax.devices()
t2 = time.time()
print("@@overlap " + json.dumps({"imports_s": t1 - t0, "devices_s": t2 - t0, "backend": jax.default_backend()}))
'''


def run_once(mode: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "ICARUS_JAX_NO_COMPILE_CACHE"}
    return child_json(CHILD, [repr(time.time()), mode], "@@overlap ", env)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    runs = alternating(run_once, ("after", "beside"), args.repeats)
    rows = []
    for mode in ("after", "beside"):
        mine = [r for r in runs if r["mode"] == mode]
        rows.append({"backend started": mode, "runs": len(mine),
                     "imports done s (median)": f"{statistics.median(r['imports_s'] for r in mine):.2f}",
                     "devices ready s (median)": f"{statistics.median(r['devices_s'] for r in mine):.2f}",
                     "devices ready s (each)": " ".join(f"{r['devices_s']:.2f}" for r in mine)})
    print(f"launch to the train CLI's imports and the devices ready ({runs[0]['backend']}), seconds since launch")
    print_table(rows, list(rows[0]))
    from bench.common import device_info
    write_json(args.json, {"bench": "import_overlap", "info": device_info(), "args": vars(args), "runs": runs})


if __name__ == "__main__":
    main()
