"""The periodic Track Alpha evaluation of a training run, compiled once per run and ahead of time.

`PeriodicEvaluator` compiles the harness's rollouts from the parameters' shapes alone, ahead of
time, in a thread (XLA compiles release the GIL) that the loop starts beside the training step's
compile once the step's tracing is done, its rollouts side by side, or right after that compile
on a small host (`train.loop.SPARE_CORES_FOR_COMPILE`): no evaluation ever compiles inside the
loop. Their traced forms are kept on disk as the training programs' are
(`icarus_jax.program_cache`), so a second start of a run neither traces nor compiles them (on this
CPU 1.3 s, against 8.3 s to trace them again). With `n_seeds`, one vmapped call scores every seed
of a sweep.

Each evaluation scores the Track Alpha benchmark (for the logs) and the validation sets of
`icarus_jax.eval.selection` (Track Alpha from other seeds, reusing the benchmark's compiled
rollout, and random last-stage courses), which alone choose best/.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp

from icarus_jax.config import TrainConfig
from icarus_jax.eval.harness import (
    EvalCourse, course_name, default_max_steps, default_seed_base, harness_hash, make_eval_env, resolve_course)
from icarus_jax.eval.kpis import summarize
from icarus_jax.eval.rollout import rollout_fn
from icarus_jax.eval.selection import SELECTION_RULE, pooled_kpis, validation_sets
from icarus_jax.program_cache import cached_jit
from icarus_jax.train.networks import DeterministicPolicy
from icarus_jax.train.policy import modules_for
from icarus_jax.train.step import program_key


def _abstract(tree):
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), tree)


class PeriodicEvaluator:
    """`evaluator(params) -> results document` (a list of them, one per seed, with `n_seeds`)."""

    def __init__(self, config: TrainConfig, n_seeds: int | None = None, course: EvalCourse = "track_alpha",
                 max_steps: int | None = None):
        policy = DeterministicPolicy(modules_for(config))
        course = resolve_course(course)  # a run trained for a track scores that track
        max_steps = default_max_steps(course) if max_steps is None else max_steps
        self.course, self.max_steps, self.action_mode = course, max_steps, config.action_mode
        self.n_seeds = n_seeds
        self.seed_base = default_seed_base(course)
        self.episodes = config.eval_episodes
        # (course, seed base) of every set scored each time: the benchmark (or the run's track), then
        # validation (for a track: its own validation seeds, reusing its compiled rollout).
        self.sets = [(course, self.seed_base)] + [(v.course, v.seed_base)
                                                  for v in validation_sets(self.episodes, course)]
        self.envs, self._rollouts = {}, {}
        for name in dict.fromkeys(c for c, _ in self.sets):
            self.envs[name] = make_eval_env(name, max_steps, config.action_mode)
            rollout = rollout_fn(self.envs[name], policy, max_steps, False)
            rollout = rollout if n_seeds is None else jax.vmap(rollout, in_axes=(0, None))
            # Kept on disk as the training programs are (program_cache): a second start of the
            # run reads the traced rollouts back instead of tracing them beside its first chunks.
            self._rollouts[name] = cached_jit(rollout, "rollout", {
                "program": program_key(config), "course": course_name(name), "n_seeds": n_seeds,
                "harness": harness_hash(name, max_steps, config.action_mode)})
        self.env = self.envs[course]
        self.seeds = self.seed_base + jnp.arange(config.eval_episodes, dtype=jnp.uint32)
        self._compiled = None
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self.compile_s: float | None = None
        self._compile_reported = False

    def compile_async(self, params_like: Any, *, after: threading.Event | None = None,
                      parallel: bool = False) -> None:
        """Start compiling for parameters shaped like `params_like` (not read, only its shapes):
        once `after` is set, if given (the training chunk's Python work done, so the two do not
        take turns at the GIL); with `parallel`, each rollout on a thread of its own (a host with
        cores to spare; compiled alone, one H100 took 24.1 s one after the other and 19.6 s side
        by side, one H200 23.7 s and 14.4 s)."""
        if self._compiled is not None or self._thread is not None:
            return
        abstract = _abstract(params_like)
        self._thread = threading.Thread(target=self._compile, args=(abstract, after, parallel), daemon=True,
                                        name="icarus-eval-compile")
        self._thread.start()

    def _compile(self, abstract, after: threading.Event | None, parallel: bool) -> None:
        if after is not None:
            after.wait()
        t0 = time.perf_counter()
        compiled, errors = {}, []

        def compile_one(name, program):
            try:
                compiled[name] = program.compiled(abstract, self.seeds)
            except BaseException as err:  # re-raised in the loop's thread by `wait`
                errors.append(err)

        if parallel and len(self._rollouts) > 1:
            threads = [threading.Thread(target=compile_one, args=item, daemon=True, name=f"icarus-eval-compile-{i}")
                       for i, item in enumerate(self._rollouts.items())]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
        else:
            for item in self._rollouts.items():
                compile_one(*item)
                if errors:
                    break
        if errors:
            self._error = errors[0]
        else:
            self._compiled = compiled
        self.compile_s = time.perf_counter() - t0

    def wait(self) -> None:
        """Block until the ahead-of-time compile is done (re-raising its error, if any)."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def ready(self) -> bool:
        """Whether the compile is done, so that an evaluation started now does not wait for it."""
        return self._compiled is not None and (self._thread is None or not self._thread.is_alive())

    def start(self, params) -> Callable[[], dict | list[dict]]:
        """Put an evaluation of `params` on the device (waiting for the compile first, if it is
        not done) and return the function that waits for its results and builds the documents.
        The training loop starts it before the next chunk, so that the device runs the two back
        to back while the host reads the results."""
        if self._compiled is None:
            self.compile_async(params)
        self.wait()
        # One device: the compiled call takes the inputs it was compiled for (the training state
        # may be replicated over a mesh).
        params = jax.device_put(params, jax.devices()[0])
        t0 = time.perf_counter()
        outs = [self._compiled[name](params, base + jnp.arange(self.episodes, dtype=jnp.uint32))
                for name, base in self.sets]

        def finish() -> dict | list[dict]:
            raws = jax.device_get(outs)
            run_s = time.perf_counter() - t0
            compile_s = 0.0 if self._compile_reported else float(self.compile_s or 0.0)
            self._compile_reported = True
            timing = {"compile_s": compile_s, "run_s": run_s}
            if self.n_seeds is None:
                return self._document(raws, timing)
            return [self._document([jax.tree_util.tree_map(lambda x: x[k], raw) for raw in raws], timing)
                    for k in range(self.n_seeds)]

        return finish

    def __call__(self, params) -> dict | list[dict]:
        return self.start(params)()

    def _document(self, raws, timing) -> dict:
        results = [summarize(raw, course=name, seed_base=base, max_steps=self.max_steps,
                             dt_s=self.env.dt, timing=timing, action_mode=self.action_mode)
                   for raw, (name, base) in zip(raws, self.sets)]
        benchmark, validation = results[0], results[1:]
        sets = validation_sets(self.episodes, self.course)
        return {**dict(benchmark), "validation": {
            "rule": SELECTION_RULE, "kpis": pooled_kpis(validation),
            "sets": [{**v.describe(), "harness_hash": r.harness_hash, "kpis": r.kpis}
                     for v, r in zip(sets, validation)]}}
