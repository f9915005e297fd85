#!/usr/bin/env bash
# One device call's worth of GPU measurements (issue 13): env vs the bare-MJX reference, the
# per-part profile of a training iteration, fused training throughput, Brax's PPO on the same
# env in the same process, start-up cold/warm, then the default command. Works in $WORK/r and
# packs what comes back into $OUT (below). Usage (from the repo root, wheels in .whl):
#   bash bench/gpu_session.sh [parts...]     parts: env profile train brax startup compile default sweep braxfast export physics importtime updateops overlap xlaflags evalcompile firsts firstcall abstartup
#   and sweep:NAME:FLAGS, a seed sweep with the config flags FLAGS (commas for spaces), e.g.
#   sweep:mb32:--seeds,4,--num-minibatches,32 (then its promotion/collapse summary); and
#   reliability:NAME:FLAGS, the same with bench.reliability's per-seed table and held-out courses
#   (e.g. reliability:ten:--seeds,10; HELDOUT=N episodes, 0 for none; CADENCE=K adds the grade best/ would have had with an evaluation every K iterations); and run:NAME:FLAGS, one
#   training command with FLAGS, timed launch to exit; and trainx:NAME:XLAFLAGS, the default preset's
#   training throughput (8192 envs, 32 minibatches) with XLA_FLAGS=XLAFLAGS (its own process; '+' for spaces), and
#   startupx:NAME:XLAFLAGS, the start-up bench's cold run (STARTUP_RUNS for others) with them and its program list;
#   ab:NAME:FLAGS, the default preset's throughput of this tree against $BASE_TAR's (an earlier commit), in turns,
#   and abstartup, the start-up bench the same way; abrun:NAME:FLAGS, the training command (`python -m icarus_jax.train
#   --no-progress FLAGS`) the same way, each run's loop time and env steps per second from its results.json;
#   trainarg:NAME:ARGS and
#   profilearg:NAME:ARGS, that throughput and the profile with the benches' own flags ARGS (e.g.
#   trainarg:perarray:--optimizer,per-array). Every run or sweep NAME
#   of this invocation comes back as one NAME.tgz (its best/ and policy/ folders, metrics, results, config,
#   evaluations; no checkpoints), the logs and tables as logs.tgz: a call brings back only a few files (8 on
#   2026-12-23), and a warm machine keeps earlier calls' runs in $WORK. SKIP_INSTALL=1 uses the installed
#   packages (a CPU dry run).
set -u
export PYTHONUNBUFFERED=1
if [ -z "${SKIP_INSTALL:-}" ]; then export PYTHONPATH=$PWD/.site; fi
if [ -z "${SKIP_INSTALL:-}" ] && [ ! -f .site/.installed.$PPID ]; then  # a second invocation from the same shell reuses it
  # Byte-compiled at install, as pip does for a user: a first import that compiles them would be
  # counted in the first start-up measured (imports 13.1 s cold against 8.4 s warm on 2026-12-24).
  python3 -m pip install -q --no-index --no-deps --no-cache-dir --upgrade --target .site .whl/*.whl || exit 1
  python3 -m pip install -q --no-index --no-deps --no-build-isolation --target .site . && touch .site/.installed.$PPID || exit 1
fi
# Work outside $OUT (checkpoints and event files would not fit what comes back); after every part
# its runs and the logs are packed into $OUT, so a call cut off by its time limit keeps the parts done.
O=${OUT:-/tmp/out}; R=${WORK:-/tmp/gpu_session}/r; mkdir -p "$R" "$O"
since=$(mktemp)  # runs changed after this are this invocation's
trap 'rm -f "$since"' EXIT
pack() {
  for d in "$R"/*/; do
    [ -d "$d" ] && [ "$d" -nt "$since" ] || continue
    name=$(basename "$d")
    (cd "$R" && find "$name" -type f \( -path '*/best/*' -o -path '*/policy/*' -o -name 'metrics.jsonl' -o -name '*.json' \) \
       -not -path '*/checkpoints/*') | tar czf "$O/$name.tgz" -C "$R" -T -
  done
  (cd "$R" && find . -maxdepth 1 -type f) | tar czf "$O/logs.tgz" -C "$R" -T -
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>&1 | tee "$R/gpu.txt"
git log -1 --format='commit %H %cd' 2>/dev/null | tee -a "$R/gpu.txt"
echo "cpus $(nproc)" | tee -a "$R/gpu.txt"
python3 -c "import jax, mujoco, sys; print(jax.__version__, mujoco.__version__, sys.version)" | tee -a "$R/gpu.txt"
parts=${*:-env profile train brax startup default}
t0=$(date +%s)
run() { local name=$1; shift; echo "=== $name $(($(date +%s) - t0)) s"; timeout "$TMO" "$@" > "$R/$name.log" 2>&1; echo "rc=$?" >> "$R/$name.log"; tail -25 "$R/$name.log"; }
# base_tree: $BASE_TAR (`git archive -o .ab/base.tar <commit>`, carried) unpacked once into $B,
# with this tree's benches, for the A/B parts below.
B=${WORK:-/tmp/gpu_session}/base
base_tree() { [ -d "$B/bench" ] || { mkdir -p "$B" && tar -xf "$BASE_TAR" -C "$B" && cp bench/*.py "$B/bench/"; } || exit 1; }
# ab NAME CMD...: CMD (a bench, with --json added) on $BASE_TAR's code and on this tree's, in turns,
# AB_REPEATS times each; the base runs from its own source tree.
ab() {
  local name=$1 i side dir; shift
  base_tree
  for i in $(seq "${AB_REPEATS:-2}"); do for side in base new; do
    dir=$PWD; [ "$side" = base ] && dir=$B
    (cd "$dir" && TMO=${AB_TMO:-150} run "${name}_$side$i" "$@" --json "$R/${name}_$side$i.json")
  done; done
}
for part in $parts; do case $part in
  env) TMO=150 run env python3 -m bench.env_throughput --batch 8192 65536 --steps 50 --repeats 5 --policy --reference --json "$R/env.json";;
  profile) TMO=150 run profile python3 -m bench.profile_step --envs 8192 --env-step --trace "$R/trace" --json "$R/profile.json";;
  train) TMO=240 run train python3 -m bench.train_throughput --envs 8192 32768 --minibatches 32 --chunk 2 --repeats 3 --json "$R/train.json";;
  trainx:*) name=${part#trainx:}; flags=${name#*:}; name=${name%%:*}  # the default preset's throughput with XLA_FLAGS=FLAGS ('+' for spaces)
    XLA_FLAGS="${flags//+/ }" TMO=100 run "train_$name" python3 -m bench.train_throughput --envs 8192 --minibatches 32 --chunk 2 --repeats 3 --json "$R/train_$name.json";;
  ab:*) name=${part#ab:}; flags=${name#*:}; name=${name%%:*}  # this tree's default-preset throughput and $BASE_TAR's, in turns
    # (the train bench's flags FLAGS, e.g. --trace,DIR)
    ab "$name" python3 -m bench.train_throughput --envs "${AB_ENVS:-8192}" --minibatches 32 --chunk 10 --repeats 7 ${flags//,/ };;
  abrun:*) name=${part#abrun:}; flags=${name#*:}; name=${name%%:*}  # one training command on $BASE_TAR's code and this tree's, in turns
    base_tree
    for i in $(seq "${AB_REPEATS:-2}"); do for side in base new; do
      dir=$PWD; [ "$side" = base ] && dir=$B
      (cd "$dir" && TMO=${RUN_TMO:-200} run "${name}_$side$i" python3 -m icarus_jax.train --out "$R/${name}_$side$i" --no-progress ${flags//,/ })
      python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[2], 'loop', round(r['wall_s'], 2), 's, env steps/s', round(r['env_steps_per_s']), ', first chunk', round(r['compile_and_first_chunk_s'], 2), 's')" \
        "$R/${name}_$side$i/results.json" "${name}_$side$i" | tee -a "$R/$name.ab"
    done; done;;
  abstartup) ab startup python3 -m bench.startup --preset default --runs ${STARTUP_RUNS:-cold warm} --programs;;  # the same for start-up
  firstcall) TMO=${FIRSTCALL_TMO:-200} run firstcall python3 -m bench.startup --preset default --runs cold warm --programs \
      --trace-first-call "$R/firstcall_trace" --json "$R/firstcall.json";;  # the warm start's first chunk call, profiled
  trainarg:*) name=${part#trainarg:}; flags=${name#*:}; name=${name%%:*}  # the same with the bench's own flags, e.g. --optimizer,per-array
    TMO=100 run "train_$name" python3 -m bench.train_throughput --envs 8192 --minibatches 32 --chunk 2 --repeats 3 ${flags//,/ } --json "$R/train_$name.json";;
  profilearg:*) name=${part#profilearg:}; flags=${name#*:}; name=${name%%:*}  # the profile with the bench's own flags
    TMO=150 run "profile_$name" python3 -m bench.profile_step --envs 8192 --env-step ${flags//,/ } --json "$R/profile_$name.json";;
  updateops) TMO=120 run updateops python3 -m bench.update_ops --json "$R/update_ops.json";;  # the PPO update, flat vs per-array optimizer
  evalcompile) TMO=${EVAL_TMO:-300} run evalcompile python3 -m bench.eval_compile --repeats ${EVAL_REPEATS:-2} --json "$R/eval_compile.json";;  # the evaluator's two rollouts on one thread or two
  firsts) TMO=${FIRSTS_TMO:-300} run firsts python3 -m bench.first_s --modes early loop --repeats ${FIRSTS_REPEATS:-1} --limit-s 140 --json "$R/first_s.json";;  # launch to the first S, the evaluator compiled early or with the loop
  overlap) TMO=150 run overlap python3 -m bench.import_overlap --repeats 4 --json "$R/import_overlap.json";;  # the backend started beside the imports or after
  xlaflags) TMO=60 run xlaflags env XLA_FLAGS=--help python3 -c "import jax; jax.numpy.zeros(1)";;  # every XLA flag this jaxlib knows
  importtime) TMO=60 run importtime python3 -X importtime -c "import icarus_jax.train.cli, icarus_jax.train.loop, jax; jax.devices()"  # the modules' cumulative import times
    sort -t'|' -k2 -n -r "$R/importtime.log" | head -30 > "$R/importtime.top"; cat "$R/importtime.top";;
  brax) TMO=150 run brax python3 bench/brax_peer.py --num-envs 8192 --steps 40000000 --chunks 3 --json "$R/brax.json";;
  startupx:*) name=${part#startupx:}; flags=${name#*:}; name=${name%%:*}  # start-up with XLA_FLAGS=FLAGS ('+' for spaces), cold unless STARTUP_RUNS
    XLA_FLAGS="${flags//+/ }" TMO=150 run "startup_$name" python3 -m bench.startup --preset default --runs ${STARTUP_RUNS:-cold} --programs --json "$R/startup_$name.json";;
  startup) TMO=150 run startup python3 -m bench.startup --preset default --runs cold warm --json "$R/startup.json";;
  compile) TMO=200 run compile python3 -m bench.compile_parts --json "$R/compile_parts.json";;
  default) TMO=200 run default python3 -m icarus_jax.train --out "$R/default_run" --no-progress;;
  sweep) TMO=330 run sweep python3 -m icarus_jax.train --seeds 5 --out "$R/sweep" --no-progress;;
  export) TMO=200 run export python3 -m pytest -q -p no:cacheprovider tests/test_export.py;;
  physics) TMO=200 run physics python3 -m pytest -q -p no:cacheprovider tests/test_physics.py tests/test_substep.py;;
  braxfast) TMO=200 run brax python3 bench/brax_peer.py --num-envs 8192 --steps 40000000 --chunks 3 --brax-curve off --json "$R/brax.json";;
  sweep:*) name=${part#sweep:}; flags=${name#*:}; name=${name%%:*}
    TMO=${SWEEP_TMO:-420} run "$name" python3 -m icarus_jax.train --out "$R/$name" --no-progress ${flags//,/ }
    python3 -m bench.promotion_collapse "$R/$name" > "$R/$name.collapse" 2>&1; tail -1 "$R/$name.collapse";;
  reliability:*) name=${part#reliability:}; flags=${name#*:}; name=${name%%:*}  # N seeds as one sweep
    TMO=${SWEEP_TMO:-540} run "$name" python3 -m icarus_jax.train --out "$R/$name" --no-progress ${flags//,/ }
    # then best/ of every seed on 1,000 held-out random and random_max courses, if time allows
    timeout "${HELDOUT_TMO:-150}" python3 -m bench.reliability --analyse "$R/$name" --cadence "${CADENCE:-0}" --heldout "${HELDOUT:-1000}" \
      --json "$R/$name.reliability.json" > "$R/$name.reliability" 2>&1 ||
      python3 -m bench.reliability --analyse "$R/$name" --cadence "${CADENCE:-0}" --json "$R/$name.reliability.json" > "$R/$name.reliability" 2>&1
    cat "$R/$name.reliability";;
  run:*) name=${part#run:}; flags=${name#*:}; name=${name%%:*}  # one command, as a user runs it
    s0=$(python3 -c 'import time; print(time.time())')
    TMO=${RUN_TMO:-200} run "$name" python3 -m icarus_jax.train --out "$R/$name" --no-progress ${flags//,/ }
    # launch_unix: when it was launched, against which its evaluations' files are timed (their mtimes)
    python3 -c "import json,sys,time; json.dump({'wall_s': time.time() - float(sys.argv[1]), 'launch_unix': float(sys.argv[1]), 'command': sys.argv[2]}, open(sys.argv[3], 'w'))" \
      "$s0" "python -m icarus_jax.train ${flags//,/ }" "$R/$name/command_wall_s.json"
    python3 -m bench.reliability --analyse "$R/$name" --cadence "${CADENCE:-0}" --json "$R/$name.reliability.json" > "$R/$name.reliability" 2>&1
    cat "$R/$name.reliability";;
esac; pack; done
ls -la "$O"
echo "total $(($(date +%s) - t0)) s"
