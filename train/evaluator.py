"""The periodic Track Alpha evaluation of a training run, compiled once per run and ahead of time.

`PeriodicEvaluator` lowers and compiles the harness's rollout from the parameters' shapes alone
(`jax.jit(...).lower(...).compile()`), in a thread started before the first training chunk: XLA
compiles release the GIL, so the evaluator compiles while the training step compiles and runs,
and no evaluation ever compiles inside the loop. With `n_seeds`, one vmapped call scores every
seed of a sweep.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import jax
import jax.numpy as jnp

from icarus_jax.config import TrainConfig
from icarus_jax.eval.harness import MAX_STEPS, _rollout_fn, default_seed_base, make_eval_env, summarize
from icarus_jax.envs.observation import OBS_SIZE
from icarus_jax.train.networks import make_networks, make_policy_fn


def _abstract(tree):
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), tree)


class PeriodicEvaluator:
    """`evaluator(params) -> results document` (a list of them, one per seed, with `n_seeds`)."""

    def __init__(self, config: TrainConfig, n_seeds: int | None = None, course: str = "track_alpha",
                 max_steps: int = MAX_STEPS):
        nets, _ = make_networks(OBS_SIZE, 4, config.hidden, jax.random.PRNGKey(0), config.init_log_std)
        self.course, self.max_steps, self.action_mode = course, max_steps, config.action_mode
        self.n_seeds = n_seeds
        self.seed_base = default_seed_base(course)
        self.env = make_eval_env(course, max_steps, config.action_mode)
        rollout = _rollout_fn(self.env, make_policy_fn(nets), max_steps, False)
        self._rollout = rollout if n_seeds is None else jax.vmap(rollout, in_axes=(0, None))
        self.seeds = self.seed_base + jnp.arange(config.eval_episodes, dtype=jnp.uint32)
        self._compiled = None
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self.compile_s: float | None = None
        self._compile_reported = False

    def compile_async(self, params_like: Any) -> None:
        """Start compiling for parameters shaped like `params_like` (not read, only its shapes)."""
        if self._compiled is not None or self._thread is not None:
            return
        abstract = _abstract(params_like)
        self._thread = threading.Thread(target=self._compile, args=(abstract,), daemon=True,
                                        name="icarus-eval-compile")
        self._thread.start()

    def _compile(self, abstract) -> None:
        t0 = time.perf_counter()
        try:
            self._compiled = jax.jit(self._rollout).lower(abstract, self.seeds).compile()
        except BaseException as err:  # re-raised in the loop's thread by `wait`
            self._error = err
        self.compile_s = time.perf_counter() - t0

    def wait(self) -> None:
        """Block until the ahead-of-time compile is done (re-raising its error, if any)."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def __call__(self, params) -> dict | list[dict]:
        if self._compiled is None:
            self.compile_async(params)
        self.wait()
        # One device: the compiled call takes the inputs it was compiled for (the training state
        # may be replicated over a mesh).
        params = jax.device_put(params, jax.devices()[0])
        t0 = time.perf_counter()
        raw = jax.device_get(self._compiled(params, self.seeds))
        run_s = time.perf_counter() - t0
        compile_s = 0.0 if self._compile_reported else float(self.compile_s or 0.0)
        self._compile_reported = True
        timing = {"compile_s": compile_s, "run_s": run_s}
        if self.n_seeds is None:
            return self._document(raw, timing)
        return [self._document(jax.tree_util.tree_map(lambda x: x[k], raw), timing)
                for k in range(self.n_seeds)]

    def _document(self, raw, timing) -> dict:
        result = summarize(raw, course=self.course, seed_base=self.seed_base, max_steps=self.max_steps,
                           dt_s=self.env.dt, timing=timing, action_mode=self.action_mode)
        return dict(result)
