"""JAX's backend started beside the imports or after them: launch to the train CLI's modules
imported, the devices ready and a first array on the device.

    python -m bench.import_overlap --repeats 5

Each run is a fresh `python` process doing what the train CLI does before its config: the
runtime's `configure()` (the MuJoCo/MJX import, the cache) and the CLI's modules, then
`jax.devices()`. "after" is that as the CLI does it (the backend starts at its first use);
"beside" first calls `runtime.start_backend()`, as the train CLI now does: a thread starts the
backend (on a GPU: the CUDA client, its libraries and memory pool, in JAX's C++ code) and puts a
first small array on the device, whose first transfer sets up the host-to-device path (about
1.2 s of a GPU host's start, 2026-12-24), so both can overlap the imports; the main thread's
first use waits for it (JAX's own lock). The two alternate, so a machine's slow minute falls on
both; medians are printed.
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
import numpy as np
from icarus_jax import runtime
if sys.argv[2] == "beside":  # what the train CLI does first
    runtime.start_backend()
runtime.configure(gl=False)
from icarus_jax.train import cli, loop  # noqa: F401
t1 = time.time()
import jax
jax.devices()
t2 = time.time()
jax.device_put(np.arange(4, dtype=np.int32)).block_until_ready()
t3 = time.time()
print("@@overlap " + json.dumps({"imports_s": t1 - t0, "devices_s": t2 - t0, "transfer_s": t3 - t0,
                                  "backend": jax.default_backend()}))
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
                     "devices ready s (each)": " ".join(f"{r['devices_s']:.2f}" for r in mine),
                     "first array on the device s (median)": f"{statistics.median(r['transfer_s'] for r in mine):.2f}",
                     "(each)": " ".join(f"{r['transfer_s']:.2f}" for r in mine)})
    print(f"launch to the train CLI's imports, the devices ready and a first array put on them "
          f"({runs[0]['backend']}), seconds since launch")
    print_table(rows, list(rows[0]))
    from bench.common import device_info
    write_json(args.json, {"bench": "import_overlap", "info": device_info(), "args": vars(args), "runs": runs})


if __name__ == "__main__":
    main()
